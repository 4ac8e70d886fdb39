import "./style.css";
import { App, el, report } from "./app";
import { mountDrive } from "./views/drive";
import { mountMaps, selected } from "./views/maps";
import { mountNavigate } from "./views/navigate";
import { mountSim } from "./views/sim";

const app = new App();

// Tabs.
const tabs = [...document.querySelectorAll<HTMLButtonElement>(".tabs button")];
export function show(view: string) {
  for (const t of tabs) t.setAttribute("aria-selected", String(t.dataset.view === view));
  for (const v of document.querySelectorAll<HTMLElement>(".view")) v.dataset.active = String(v.id === `view-${view}`);
  history.replaceState(null, "", `#${view}`);
}
for (const t of tabs) t.addEventListener("click", () => show(t.dataset.view ?? "drive"));
show(location.hash.slice(1) || "drive");

// Connection, robot and mode, always visible.
const connection = el("connection");
app.connection.subscribe((c) => {
  connection.dataset.state = c;
  connection.textContent = c === "open" ? "connected" : c === "connecting" ? "connecting…" : "reconnecting…";
});
const robotState = el("robot-state");
const compute = el("compute");
const mode = el("mode");
const estop = el<HTMLButtonElement>("estop");
app.state.subscribe((s) => {
  if (!s) return;
  robotState.textContent = `robot: ${s.robot.id} ${s.robot.connected ? "live" : "silent"}`;
  robotState.dataset.state = s.robot.connected ? "open" : "closed";
  compute.textContent = `compute: ${s.compute.backend}`;
  compute.title = `Where costmaps are computed: ${s.compute.description}`;
  const holder = s.control.lease_holder;
  mode.textContent = s.control.mode + (holder ? ` · ${holder === app.client ? "you drive" : `${holder} drives`}` : "");
  mode.dataset.mode = s.control.mode;
  estop.dataset.engaged = String(s.control.estop);
  estop.textContent = s.control.estop ? "RELEASE" : "STOP";
});
function toggleEstop() {
  const engaged = app.state.value?.control.estop ?? false;
  app.api.post("/estop", { engaged: !engaged }).catch(report);
}
estop.addEventListener("click", toggleEstop);
window.addEventListener("keydown", (e) => {
  if (e.code === "Space" && !(e.target instanceof HTMLInputElement)) {
    e.preventDefault();
    // Space only ever stops; releasing takes the button.
    if (!app.state.value?.control.estop) app.api.post("/estop", { engaged: true }).catch(report);
  }
});

mountDrive(app);
mountMaps(app, show);
mountNavigate(app);
mountSim(app);

// 3D: the viewer page is loaded (or reloaded for another map) when its tab opens.
const viewer = el<HTMLIFrameElement>("viewer-3d");
for (const t of tabs) {
  if (t.dataset.view !== "3d") continue;
  t.addEventListener("click", () => {
    const map = selected.map?.id;
    const src = `/meshcat/viewer.html${map ? `?map=${map}` : ""}`;
    if (viewer.getAttribute("src") !== src) viewer.src = src;
  });
}
