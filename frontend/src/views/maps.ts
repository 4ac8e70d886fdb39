// Maps: recordings → build jobs (progress, cancel) → maps; a map's filmstrip; click a goal.
import { App, el, emptyState, report, toast } from "../app";
import type { Schemas } from "../api/client";
import { clickToPixel } from "../geometry";
import { EMPTY_JOBS, EMPTY_RECORDINGS, emptyGoals, emptyMaps } from "../guide";

type Recording = Schemas["Recording"];
type MapInfo = Schemas["MapInfo"];
type Job = Schemas["Job"];
type Goal = Schemas["GoalInfo"];

/** The map the operator works on; other views read it (the floor plan draws its route). */
export const selected: { map: MapInfo | null; goals: Goal[]; listeners: Array<() => void> } = {
  map: null,
  goals: [],
  listeners: [],
};

function item(text: string, ...buttons: HTMLElement[]): HTMLLIElement {
  const li = document.createElement("li");
  const span = document.createElement("span");
  span.textContent = text;
  li.append(span, ...buttons);
  return li;
}

function button(label: string, action: () => Promise<unknown> | void, testId?: string): HTMLButtonElement {
  const b = document.createElement("button");
  b.textContent = label;
  if (testId) b.dataset.testid = testId;
  b.addEventListener("click", () => {
    const result = action();
    if (result instanceof Promise) result.catch(report);
  });
  return b;
}

/** What other views ask of Maps. */
export interface MapsView {
  /** Opens map `id` (its filmstrip, its goals for Navigate), as its Open button does. */
  openMap(id: number): Promise<void>;
}

export function mountMaps(app: App, show: (view: string) => void): MapsView {
  const recordingsList = el("recordings");
  const jobsList = el("jobs");
  const mapsList = el("maps");
  const goalsList = el("goals");
  const filmstrip = el("filmstrip");
  const frameImage = el<HTMLImageElement>("frame-image");
  const mask = el<HTMLImageElement>("goal-mask");
  const title = el("map-title");
  const goalName = el<HTMLInputElement>("goal-name");
  let frame = 0;
  const jobs = new Map<number, Job>();
  const empty = (list: HTMLElement, items: HTMLElement[], state: Parameters<typeof emptyState>[0]) =>
    list.replaceChildren(...(items.length ? items : [emptyState(state, show)]));
  const progress = (p: { recordings?: number; maps?: number; goals?: number }) => app.progress.set({ ...app.progress.value, ...p });

  async function refresh() {
    const [recordings, maps, allJobs] = await Promise.all([
      app.api.get<Recording[]>("/recordings"),
      app.api.get<MapInfo[]>("/maps"),
      app.api.get<Job[]>("/jobs"),
    ]);
    empty(
      recordingsList,
      recordings
        .slice()
        .reverse()
        .map((r) =>
          item(
            `${r.name} · ${r.frames} frames · ${r.route_length.toFixed(1)} m · ${r.state}`,
            button("Build map", () => build(r), `build-${r.id}`),
            button("Delete", async () => {
              if (confirm(`Delete recording "${r.name}"? Maps built from it stay.`)) {
                await app.api.del(`/recordings/${r.id}`);
                await refresh();
              }
            }),
          ),
        ),
      EMPTY_RECORDINGS,
    );
    for (const j of allJobs) jobs.set(j.id, j);
    renderJobs();
    empty(
      mapsList,
      maps
        .slice()
        .reverse()
        .map((m) =>
          item(
            `${m.name} · ${m.frames} frames · ${m.nodes} nodes · ${m.matcher}`,
            button("Open", () => open(m), `open-map-${m.id}`),
            button("Delete", async () => {
              if (confirm(`Delete map "${m.name}" and its goals?`)) {
                await app.api.del(`/maps/${m.id}`);
                if (selected.map?.id === m.id) {
                  selected.map = null;
                  selected.goals = [];
                  for (const l of selected.listeners) l();
                }
                await refresh();
              }
            }),
          ),
        ),
      emptyMaps(recordings.length),
    );
    if (!selected.map) renderGoals();
    progress({ recordings: recordings.length, maps: maps.length });
  }

  function renderJobs() {
    const recent = [...jobs.values()].sort((a, b) => b.id - a.id).slice(0, 5);
    empty(
      jobsList,
      recent.map((j) => {
        const bar = document.createElement("progress");
        bar.max = 1;
        bar.value = j.progress;
        const li = item(`job ${j.id} · ${j.state} · ${j.message}`, bar);
        li.dataset.testid = `job-${j.id}`;
        li.dataset.state = j.state;
        if (j.state === "running" || j.state === "queued") {
          li.append(button("Cancel", () => app.api.post(`/jobs/${j.id}/cancel`)));
        }
        return li;
      }),
      EMPTY_JOBS,
    );
  }

  async function build(r: Recording) {
    const job = await app.api.post<Job>("/maps", { recording: r.id });
    jobs.set(job.id, job);
    renderJobs();
    toast(`building a map of "${r.name}"`);
  }

  app.messages.subscribe((m) => {
    if (m?.type !== "job") return;
    jobs.set(m.job.id, m.job);
    renderJobs();
    if (m.job.state === "done" || m.job.state === "failed" || m.job.state === "cancelled") void refresh().catch(report);
  });

  async function open(m: MapInfo) {
    selected.map = m;
    title.textContent = `${m.name} (${m.frames} frames)`;
    filmstrip.replaceChildren(
      ...Array.from({ length: m.frames }, (_, i) => {
        const img = document.createElement("img");
        img.loading = "lazy";
        img.src = app.api.url(`/maps/${m.id}/frames/${i}/image`);
        img.alt = `frame ${i}`;
        img.dataset.frame = String(i);
        img.addEventListener("click", () => pick(i));
        return img;
      }),
    );
    pick(m.frames - 1);
    await loadGoals();
    for (const l of selected.listeners) l();
  }

  function pick(i: number) {
    if (!selected.map) return;
    frame = i;
    frameImage.src = app.api.url(`/maps/${selected.map.id}/frames/${i}/image`);
    frameImage.dataset.frame = String(i);
    mask.removeAttribute("src");
    for (const img of filmstrip.querySelectorAll("img")) img.dataset.selected = String(img.dataset.frame === String(i));
  }

  frameImage.addEventListener("click", async (e) => {
    const m = selected.map;
    if (!m) return;
    const pixel = clickToPixel({ x: e.clientX, y: e.clientY }, frameImage.getBoundingClientRect(), {
      width: frameImage.naturalWidth,
      height: frameImage.naturalHeight,
    });
    if (!pixel) return;
    try {
      const goal = await app.api.post<Goal>(`/maps/${m.id}/goals`, {
        frame,
        x: pixel[0],
        y: pixel[1],
        ...(goalName.value.trim() ? { name: goalName.value.trim() } : {}),
      });
      mask.src = app.api.url(`/goals/${goal.id}/mask`);
      toast(`goal "${goal.name}": ${goal.pixels} pixels (${goal.region}), ${goal.reachable_nodes} nodes reach it`);
      await loadGoals();
    } catch (err) {
      report(err);
    }
  });

  async function loadGoals() {
    const m = selected.map;
    if (!m) return;
    selected.goals = await app.api.get<Goal[]>(`/maps/${m.id}/goals`);
    renderGoals();
    progress({ goals: selected.goals.length });
    for (const l of selected.listeners) l();
  }

  function renderGoals() {
    empty(
      goalsList,
      selected.goals.map((g) =>
        item(
          `${g.name} · frame ${g.frame} · ${g.pixels} px`,
          button("Show", () => {
            pick(g.frame);
            mask.src = app.api.url(`/goals/${g.id}/mask`);
          }),
          button(
            "Navigate",
            async () => {
              await app.api.post("/navigation/start", { goal: g.id });
              show("navigate");
            },
            `navigate-${g.id}`,
          ),
          button("Delete", async () => {
            await app.api.del(`/goals/${g.id}`);
            await loadGoals();
          }),
        ),
      ),
      emptyGoals(selected.map !== null),
    );
  }

  // A recording that just stopped is listed (and counts for the guide) without a visit to Maps.
  let recording = false;
  app.state.subscribe((s) => {
    if (!s) return;
    const now = Boolean(s.recording);
    if (recording && !now) void refresh().catch(report);
    recording = now;
  });

  for (const t of document.querySelectorAll<HTMLButtonElement>(".tabs button")) {
    if (t.dataset.view === "maps") t.addEventListener("click", () => void refresh().catch(report));
  }
  void refresh().catch(report);
  return {
    async openMap(id: number) {
      if (selected.map?.id === id) return loadGoals();
      await open(await app.api.get<MapInfo>(`/maps/${id}`));
    },
  };
}
