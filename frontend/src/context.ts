// What a reload brings back: the navigation run in progress (or just finished) with its goal's
// name, its map's goals, and the cost to go of its last minute (GET /api/v1/navigation/history).
import type { Schemas } from "./api/client";

type Navigation = Schemas["NavigationStatus"];

/** Seconds of cost to go the plot shows. */
export const HISTORY_SECONDS = 60;

/** States with a run to show after a reload. */
const RESTORED = new Set(["running", "paused", "reached"]);

/** The map and goal to bring back on load, or null when no run is worth showing. */
export function restoreTarget(nav: Navigation | null | undefined): { map: number; goal: number | null } | null {
  if (!nav || !RESTORED.has(nav.state) || nav.map == null) return null;
  return { map: nav.map, goal: nav.goal ?? null };
}

/** The goal line: "goal: end of the route" (by name; its id when the server gave no name). */
export function goalText(nav: Navigation | null | undefined): string {
  if (!nav || nav.goal == null || nav.state === "idle") return "";
  return `goal: ${nav.goal_name ?? `#${nav.goal}`}`;
}

/**
 * Cost to go over time, in the server's clock (Unix seconds): the samples of the history endpoint
 * and those the state messages bring, in time order, the last {@link HISTORY_SECONDS} of them.
 */
export class CostHistory {
  private samples: Array<{ t: number; cost: number }> = [];

  constructor(private horizon = HISTORY_SECONDS) {}

  /** One sample (a state message's cost at its `server_time`). */
  add(t: number, cost: number) {
    if (!Number.isFinite(t) || !Number.isFinite(cost)) return;
    const last = this.samples[this.samples.length - 1];
    if (last && t <= last.t) {
      if (t === last.t) last.cost = cost;
      else this.merge([{ t, cost }]);
      return;
    }
    this.samples.push({ t, cost });
    this.trim();
  }

  /** Samples from the server's history, merged with what is here (one per time). */
  merge(samples: ReadonlyArray<{ t: number; cost: number }>) {
    const byTime = new Map(this.samples.map((s) => [s.t, s.cost]));
    for (const s of samples) if (Number.isFinite(s.t) && Number.isFinite(s.cost)) byTime.set(s.t, s.cost);
    this.samples = [...byTime].map(([t, cost]) => ({ t, cost })).sort((a, b) => a.t - b.t);
    this.trim();
  }

  clear() {
    this.samples = [];
  }

  get length(): number {
    return this.samples.length;
  }

  /** The samples, oldest first. */
  get points(): ReadonlyArray<{ t: number; cost: number }> {
    return this.samples;
  }

  private trim() {
    const newest = this.samples[this.samples.length - 1]?.t;
    if (newest === undefined) return;
    const first = this.samples.findIndex((s) => s.t >= newest - this.horizon);
    if (first > 0) this.samples.splice(0, first);
  }
}

/**
 * Whether a new run started (so the plot starts over): the state moved into running from
 * anything but paused, or the goal changed.
 */
export function newRun(previous: Navigation | null, next: Navigation): boolean {
  if (next.state !== "running") return false;
  if (!previous) return false;
  if (previous.goal !== next.goal) return true;
  return previous.state !== "running" && previous.state !== "paused";
}
