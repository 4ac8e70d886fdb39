// Navigate: the camera with the WayPixel costmap over it, predicted waypoints (projected and
// top-down), cost to go over time, loop timings; start / pause / stop. A reload brings back the
// run in progress (or just finished): its goal by name, its map's goals, its last minute of cost.
import { App, el, emptyState, report, showAge } from "../app";
import type { Schemas } from "../api/client";
import { insetPoint, pinholeFromFov, projectWaypoint } from "../geometry";
import type { Pinhole, Waypoint } from "../geometry";
import { CostHistory, HISTORY_SECONDS, goalText, newRun, restoreTarget } from "../context";
import { EMPTY_NAVIGATE } from "../guide";
import { selected } from "./maps";

export function mountNavigate(app: App, show: (view: string) => void, openMap: (id: number) => Promise<void>) {
  const canvas = el<HTMLCanvasElement>("nav-camera");
  const opacity = el<HTMLInputElement>("opacity");
  const goalSelect = el<HTMLSelectElement>("nav-goal");
  const stateText = el("nav-state");
  const inset = el<HTMLCanvasElement>("inset");
  const plot = el<HTMLCanvasElement>("plot");
  const timings = el<HTMLTableElement>("timings");
  const reference = el("reference");
  const legendMax = el("legend-max");
  const referenceImage = el<HTMLImageElement>("reference-image");
  const goalCurrent = el("nav-goal-current");
  /** Cost to go over time (the server's clock): the history endpoint's, then the state messages'. */
  const history = new CostHistory();
  let nav: Schemas["NavigationStatus"] | null = null;
  /** The goal to have selected in the list (the running one, after a reload). */
  let preferredGoal: number | null = null;

  // No goal yet: say where one comes from.
  const noGoals = emptyState(EMPTY_NAVIGATE, show, "p");
  el("nav-empty").replaceWith(noGoals);
  noGoals.id = "nav-empty";
  const costmapAge = el("nav-costmap-age");
  showAge(app, app.camera, el("nav-camera-age"), "camera", canvas.parentElement ?? undefined);
  showAge(app, app.costmap, costmapAge, "costmap");

  const fillGoals = () => {
    noGoals.hidden = selected.goals.length > 0;
    goalSelect.hidden = selected.goals.length === 0;
    goalSelect.replaceChildren(
      ...selected.goals.map((g) => {
        const o = document.createElement("option");
        o.value = String(g.id);
        o.textContent = `${g.name} (map ${g.map})`;
        return o;
      }),
    );
    if (preferredGoal !== null && selected.goals.some((g) => g.id === preferredGoal)) goalSelect.value = String(preferredGoal);
  };
  selected.listeners.push(fillGoals);
  fillGoals();

  el("nav-start").addEventListener("click", () => {
    const goal = Number(goalSelect.value);
    if (!goal) return report(new Error("pick a goal in Maps first"));
    app.api.post("/navigation/start", { goal }).catch(report);
  });
  el("nav-pause").addEventListener("click", () => {
    const path = nav?.state === "paused" ? "/navigation/resume" : "/navigation/pause";
    app.api.post(path).catch(report);
  });
  el("nav-stop").addEventListener("click", () => app.api.post("/navigation/stop").catch(report));

  const pinhole = (): Pinhole => {
    const r = app.state.value?.robot;
    const k = r?.intrinsics;
    if (k) return { fx: k[0], fy: k[1], cx: k[2], cy: k[3] };
    return pinholeFromFov(canvas.width, canvas.height, (120 * Math.PI) / 180);
  };

  const draw = () => {
    const ctx = canvas.getContext("2d");
    const camera = app.camera.bitmap;
    if (!ctx || !camera) return;
    if (canvas.width !== camera.width || canvas.height !== camera.height) {
      canvas.width = camera.width;
      canvas.height = camera.height;
    }
    ctx.globalAlpha = 1;
    ctx.drawImage(camera, 0, 0);
    const costmap = app.costmap.bitmap;
    // A costmap of an older frame than the camera's is still the best there is; one far older is stale.
    if (costmap && nav?.state === "running" && app.camera.sequence - app.costmap.sequence < 30) {
      ctx.globalAlpha = Number(opacity.value) / 100;
      ctx.drawImage(costmap, 0, 0, canvas.width, canvas.height);
      ctx.globalAlpha = 1;
    }
    const waypoints = (nav?.waypoints ?? []) as Waypoint[];
    const height = app.state.value?.robot.camera_height ?? 0.4;
    const k = pinhole();
    ctx.fillStyle = "#00e0ff";
    for (const w of waypoints) {
      const p = projectWaypoint(w, k, height);
      if (!p) continue;
      ctx.beginPath();
      ctx.arc(p[0], p[1], 3, 0, Math.PI * 2);
      ctx.fill();
    }
  };
  app.camera.updates.subscribe(draw);
  opacity.addEventListener("input", draw);

  const drawInset = (waypoints: Waypoint[]) => {
    const ctx = inset.getContext("2d");
    if (!ctx) return;
    const size = inset.width;
    const range = 2.5;
    ctx.clearRect(0, 0, size, size);
    ctx.strokeStyle = "#8884";
    for (let m = 0.5; m <= range; m += 0.5) {
      ctx.beginPath();
      ctx.arc(size / 2, size, (m / range) * size, Math.PI, 2 * Math.PI);
      ctx.stroke();
    }
    ctx.fillStyle = "#f80";
    ctx.beginPath();
    ctx.moveTo(size / 2, size - 14);
    ctx.lineTo(size / 2 - 7, size);
    ctx.lineTo(size / 2 + 7, size);
    ctx.fill();
    ctx.strokeStyle = "#00b8d4";
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(size / 2, size);
    for (const w of waypoints) {
      const [x, y] = insetPoint(w, size, range);
      ctx.lineTo(x, y);
    }
    ctx.stroke();
    ctx.lineWidth = 1;
  };

  const drawPlot = () => {
    const ctx = plot.getContext("2d");
    if (!ctx) return;
    const { width, height } = plot;
    ctx.clearRect(0, 0, width, height);
    plot.dataset.points = String(history.length);
    if (history.length < 2) return;
    const points = history.points;
    const now = points[points.length - 1].t;
    const top = Math.max(1, ...points.map((h) => h.cost));
    ctx.strokeStyle = "#d05";
    ctx.beginPath();
    points.forEach(({ t, cost: c }, i) => {
      const x = width - ((now - t) / HISTORY_SECONDS) * width;
      const y = height - (c / top) * (height - 12);
      if (i === 0) ctx.moveTo(x, y);
      else ctx.lineTo(x, y);
    });
    ctx.stroke();
    ctx.fillStyle = "#888";
    ctx.fillText(`cost to go (max ${top.toFixed(1)} m, last ${HISTORY_SECONDS} s)`, 4, 10);
  };

  // On load: a run in progress (or just finished) comes back with its goal, its map's goal list
  // and the last minute of its cost to go.
  let restored = false;
  async function restore(s: Schemas["NavigationStatus"]) {
    const target = restoreTarget(s);
    if (!target) return;
    preferredGoal = target.goal;
    const [samples] = await Promise.all([
      app.api.get<Schemas["CostSample"][]>("/navigation/history").catch((e) => {
        report(e);
        return [];
      }),
      openMap(target.map).catch(report),
    ]);
    history.merge(samples);
    drawPlot();
    fillGoals();
  }

  app.state.subscribe((s) => {
    if (!s) return;
    const previous = nav;
    nav = s.navigation;
    if (!restored) {
      restored = true;
      void restore(nav);
    }
    if (newRun(previous, nav)) {
      history.clear();
      preferredGoal = nav.goal ?? null;
    }
    const goal = goalText(nav);
    if (goalCurrent.textContent !== goal) goalCurrent.textContent = goal;
    const cost = nav.cost_to_go == null ? "–" : `${nav.cost_to_go.toFixed(2)} m`;
    stateText.textContent = `${nav.state} · ${cost} to go · ${nav.frames} frames · ${nav.rate_hz.toFixed(1)} Hz${nav.message ? ` · ${nav.message}` : ""}`;
    stateText.dataset.state = nav.state;
    // The costmap's age matters while one is being computed.
    costmapAge.hidden = nav.state !== "running" && nav.state !== "paused";
    el("nav-pause").textContent = nav.state === "paused" ? "Resume" : "Pause";
    legendMax.textContent = nav.costmap_max == null ? "–" : `${nav.costmap_max.toFixed(1)} m`;
    reference.textContent = nav.reference_frame == null ? "" : `reference map frame: ${nav.reference_frame}`;
    if (nav.map != null && nav.reference_frame != null) {
      const src = app.api.url(`/maps/${nav.map}/frames/${nav.reference_frame}/image`);
      if (referenceImage.getAttribute("src") !== src) referenceImage.src = src;
    }
    timings.replaceChildren(
      ...Object.entries(nav.timings).map(([stage, seconds]) => {
        const row = document.createElement("tr");
        row.innerHTML = `<td></td><td></td>`;
        row.cells[0].textContent = stage;
        row.cells[1].textContent = `${((seconds ?? 0) * 1000).toFixed(1)} ms`;
        return row;
      }),
    );
    if (nav.state === "running" && nav.cost_to_go != null) history.add(s.server_time, nav.cost_to_go);
    drawInset(nav.waypoints as Waypoint[]);
    drawPlot();
  });
}
