// Simulation: the floor plan with the robot, the selected map's teach route, the goal and the path
// driven (only the simulator knows these).
import { App, el, report } from "../app";
import type { Schemas } from "../api/client";
import { planPixel } from "../geometry";
import type { FloorPlanInfo } from "../geometry";
import { selected } from "./maps";

export function mountSim(app: App) {
  const canvas = el<HTMLCanvasElement>("floorplan");
  const poseText = el("sim-pose");
  let plan: FloorPlanInfo | null = null;
  const image = new Image();
  let route: Array<[number, number]> = [];
  const driven: Array<[number, number]> = [];

  async function load() {
    try {
      plan = await app.api.get<FloorPlanInfo>("/sim/floorplan");
      image.src = app.api.url("/sim/floorplan.png");
      await image.decode();
      canvas.width = plan.width;
      canvas.height = plan.height;
      draw();
    } catch {
      poseText.textContent = "the robot is not simulated";
    }
  }

  selected.listeners.push(async () => {
    const m = selected.map;
    if (!m) return;
    try {
      const frames = await app.api.get<Schemas["RecordedFrame"][]>(`/recordings/${m.recording}/frames`);
      route = frames.flatMap((f) => (f.world ? [[f.world[0], f.world[1]] as [number, number]] : []));
    } catch {
      // The recording may be deleted; the map still works without its route drawn.
      route = [];
    }
    draw();
  });

  function polyline(ctx: CanvasRenderingContext2D, points: Array<[number, number]>, colour: string) {
    if (!plan || points.length < 2) return;
    ctx.strokeStyle = colour;
    ctx.lineWidth = 3;
    ctx.beginPath();
    points.forEach((p, i) => {
      const [x, y] = planPixel(p, plan as FloorPlanInfo);
      if (i === 0) ctx.moveTo(x, y);
      else ctx.lineTo(x, y);
    });
    ctx.stroke();
  }

  function disc(ctx: CanvasRenderingContext2D, p: [number, number], r: number, colour: string) {
    if (!plan) return;
    const [x, y] = planPixel(p, plan);
    ctx.fillStyle = colour;
    ctx.beginPath();
    ctx.arc(x, y, r, 0, Math.PI * 2);
    ctx.fill();
  }

  function draw() {
    const ctx = canvas.getContext("2d");
    const sim = app.state.value?.sim;
    if (!ctx || !plan || !image.complete) return;
    ctx.drawImage(image, 0, 0);
    polyline(ctx, route, "#285adc");
    polyline(ctx, driven, "#dc2828");
    if (!sim) return;
    disc(ctx, [sim.start[0], sim.start[1]], 6, "#f08c14");
    if (sim.goal) disc(ctx, [sim.goal[0], sim.goal[1]], 8, "#14aa3c");
    const [x, y] = planPixel([sim.pose[0], sim.pose[1]], plan);
    const yaw = sim.pose[2];
    const r = 0.2 * plan.pixels_per_metre;
    ctx.fillStyle = "#222";
    ctx.beginPath();
    ctx.arc(x, y, r, 0, Math.PI * 2);
    ctx.fill();
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(x, y);
    ctx.lineTo(x + Math.cos(yaw) * r * 1.6, y + Math.sin(yaw) * r * 1.6);
    ctx.stroke();
  }

  app.state.subscribe((s) => {
    const sim = s?.sim;
    if (!sim) return;
    const last = driven[driven.length - 1];
    const here: [number, number] = [sim.pose[0], sim.pose[1]];
    if (!last || Math.hypot(last[0] - here[0], last[1] - here[1]) > 0.05) driven.push(here);
    poseText.textContent = `x ${sim.pose[0].toFixed(2)} z ${sim.pose[1].toFixed(2)} yaw ${sim.pose[2].toFixed(2)}`;
    draw();
  });
  el("sim-reset").addEventListener("click", () => app.api.post("/sim/reset").catch(report));
  el("sim-clear").addEventListener("click", () => {
    driven.length = 0;
    draw();
  });
  void load();
}
