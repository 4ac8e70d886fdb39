import { describe, expect, it } from "vitest";
import type { Schemas } from "../src/api/client";
import { CostHistory, goalText, newRun, restoreTarget } from "../src/context";

type Nav = Schemas["NavigationStatus"];
const nav = (over: Partial<Nav>): Nav => ({ state: "idle", frames: 0, rate_hz: 0, message: "", timings: {}, waypoints: [], ...over }) as Nav;

describe("a reload", () => {
  it("brings back a running, paused or reached run's map and goal", () => {
    for (const state of ["running", "paused", "reached"] as const) {
      expect(restoreTarget(nav({ state, map: 3, goal: 7, goal_name: "door" }))).toEqual({ map: 3, goal: 7 });
    }
    for (const state of ["idle", "stopped", "failed"] as const) {
      expect(restoreTarget(nav({ state, map: 3, goal: 7 }))).toBeNull();
    }
    expect(restoreTarget(nav({ state: "running", map: null }))).toBeNull();
    expect(restoreTarget(null)).toBeNull();
  });
  it("names the goal", () => {
    expect(goalText(nav({ state: "running", goal: 7, goal_name: "end of the route" }))).toBe("goal: end of the route");
    expect(goalText(nav({ state: "reached", goal: 7, goal_name: null }))).toBe("goal: #7");
    expect(goalText(nav({ state: "idle", goal: 7, goal_name: "x" }))).toBe("");
  });
});

describe("the cost-to-go history", () => {
  it("merges the server's samples with the live ones, in time order, one per time", () => {
    const h = new CostHistory(60);
    h.add(1000.5, 3);
    h.merge([
      { t: 990, cost: 5 },
      { t: 1000, cost: 4 },
      { t: 1000.5, cost: 3.1 },
    ]);
    h.add(1001, 2.5);
    expect(h.points).toEqual([
      { t: 990, cost: 5 },
      { t: 1000, cost: 4 },
      { t: 1000.5, cost: 3.1 },
      { t: 1001, cost: 2.5 },
    ]);
  });
  it("keeps the last minute before the newest sample", () => {
    const h = new CostHistory(60);
    h.merge(Array.from({ length: 100 }, (_, i) => ({ t: 1000 + i, cost: 100 - i })));
    expect(h.points[0].t).toBe(1039);
    expect(h.length).toBe(61);
    h.add(1200, 1);
    expect(h.points).toEqual([{ t: 1200, cost: 1 }]);
    h.add(1190, 2);
    expect(h.points).toEqual([
      { t: 1190, cost: 2 },
      { t: 1200, cost: 1 },
    ]);
    h.add(Number.NaN, 1);
    expect(h.length).toBe(2);
  });
  it("starts over with a new run, not after a pause or on the first state", () => {
    expect(newRun(null, nav({ state: "running", goal: 1 }))).toBe(false);
    expect(newRun(nav({ state: "reached", goal: 1 }), nav({ state: "running", goal: 1 }))).toBe(true);
    expect(newRun(nav({ state: "paused", goal: 1 }), nav({ state: "running", goal: 1 }))).toBe(false);
    expect(newRun(nav({ state: "running", goal: 1 }), nav({ state: "running", goal: 2 }))).toBe(true);
    expect(newRun(nav({ state: "running", goal: 1 }), nav({ state: "reached", goal: 1 }))).toBe(false);
  });
});
