import "./style.css";
import { App, el, report } from "./app";
import { connectionLabel } from "./freshness";
import { GUIDE_STEPS, guideDismissed, nextStep, setGuideDismissed } from "./guide";
import { isEstopKey } from "./keys";
import { robotWarnings } from "./status";
import type { KeyTarget } from "./keys";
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
/** Opens a view as its tab does (so its tab's listeners run: the Maps lists refresh, 3D loads). */
function go(view: string) {
  const tab = tabs.find((t) => t.dataset.view === view);
  if (tab) tab.click();
  else show(view);
}

// Connection, robot and mode, always visible. The connection is a heartbeat (state messages 10
// times a second), the robot's state its odometry's age: neither says "live" over old data.
const connection = el("connection");
const robotState = el("robot-state");
const compute = el("compute");
const mode = el("mode");
const estop = el<HTMLButtonElement>("estop");
function showLink() {
  const now = performance.now();
  const c = app.connection.value;
  connection.dataset.state = c;
  const label = connectionLabel(c, app.stateReceivedAt, now);
  connection.textContent = label.text;
  connection.title = label.title;
  const robot = app.robot(now);
  robotState.textContent = robot.label;
  robotState.title = robot.title;
  robotState.dataset.state = robot.state === "live" ? "open" : robot.state;
  document.body.dataset.link = c;
}
app.connection.subscribe(showLink);
app.clock.subscribe(showLink);
app.state.subscribe((s) => {
  showLink();
  if (!s) return;
  compute.textContent = `compute: ${s.compute.backend}`;
  compute.title =
    `Where costmaps are computed: ${s.compute.description}` +
    (s.compute.mast3r ? `\nMASt3R runs on: ${s.compute.mast3r}` : "");
  mode.textContent = s.control.mode;
  mode.dataset.mode = s.control.mode;
  showWarnings(robotWarnings(s.robot));
});

// Who drives, always in view: the driver's name ("you drive"), the one action that fits (take,
// request with its countdown, release), and, for the driver, another operator's request.
const operator = el<HTMLButtonElement>("operator");
const driver = el("driver");
const leaseAction = el<HTMLButtonElement>("lease-action");
const ask = el("ask");
const askText = el("ask-text");
const showName = () => (operator.textContent = app.hello.value?.name ?? app.name.value ?? "–");
app.name.subscribe(showName);
app.hello.subscribe(showName);
showName();
operator.addEventListener("click", () => void app.rename());
app.lease.subscribe((v) => {
  if (!v) return;
  driver.textContent = v.driver;
  driver.title = v.driverTitle;
  driver.dataset.role = v.role;
  leaseAction.textContent = v.action.label;
  leaseAction.title = v.action.title;
  leaseAction.dataset.message = v.action.message;
  leaseAction.dataset.requesting = String(app.requests.waiting && v.role === "watcher");
  ask.hidden = !v.asked;
  if (v.asked) askText.textContent = v.asked.text;
  estop.dataset.engaged = String(app.state.value?.control.estop ?? false);
  estop.dataset.action = v.estop.action ?? "none";
  estop.textContent = v.estop.label;
  estop.title = v.estop.title;
  estop.disabled = v.estop.action === null;
});
// Without a connection nobody is known to drive: the page says so rather than the last state.
app.connection.subscribe((c) => {
  leaseAction.disabled = c !== "open";
  if (c !== "closed") return;
  ask.hidden = true;
  driver.textContent = "driver: –";
  driver.title = "Not connected: who drives is not known";
  driver.dataset.role = "unknown";
});
leaseAction.addEventListener("click", () => {
  const message = leaseAction.dataset.message as "acquire" | "request" | "release";
  if (!app.send({ type: message })) return;
  if (message === "request") app.requests.sent();
  else app.requests.clear();
});
for (const [id, grant] of [["ask-grant", true], ["ask-deny", false]] as const) {
  el(id).addEventListener("click", () => {
    app.send({ type: "answer", grant });
    ask.hidden = true;
  });
}

// The robot's warnings (two publishers on a topic, refused images or odometry), red, under the bar.
const warnings = el("warnings");
const warningsList = el("warnings-list");
let shownWarnings = "";
function showWarnings(list: string[]) {
  const key = list.join("\n");
  if (key === shownWarnings) return;
  shownWarnings = key;
  warnings.hidden = list.length === 0;
  warningsList.replaceChildren(
    ...list.map((w) => {
      const li = document.createElement("li");
      li.textContent = w;
      return li;
    }),
  );
}
app.connection.subscribe((c) => c === "closed" && showWarnings([]));

// Anyone may engage the e-stop (at once, not waiting for the connection's id); releasing it is
// the driver's, and takes a free lease.
function clickEstop() {
  const action = estop.dataset.action ?? "engage";
  if (action === "none") return;
  const engaged = action === "engage";
  app.api.post("/estop", { engaged }, { urgent: engaged }).catch(report);
}
estop.addEventListener("click", clickEstop);

// Space and Escape engage the e-stop wherever the focus is (in a text field only Escape: Space
// types there). Capture phase, and the default action prevented on keydown and keyup alike, so a
// focused button is not clicked (a focused RELEASE would undo the stop) and nothing scrolls.
// They only ever stop; releasing takes the button.
const target = (e: Event): KeyTarget | null => (e.target instanceof Element ? (e.target as KeyTarget) : null);
function estopKeys(win: Window) {
  win.addEventListener(
    "keydown",
    (e) => {
      if (!isEstopKey(e, target(e))) return;
      e.preventDefault();
      if (!e.repeat) app.api.post("/estop", { engaged: true }, { urgent: true }).catch(report);
    },
    { capture: true },
  );
  for (const type of ["keyup", "keypress"] as const) {
    win.addEventListener(type, (e) => isEstopKey(e, target(e)) && e.preventDefault(), { capture: true });
  }
}
estopKeys(window);

// The order of work, for a newcomer: a four-step guide until dismissed (remembered), and the
// Guide button to bring it back.
const guide = el("guide");
const guideSteps = el("guide-steps");
function showGuide(visible: boolean) {
  guide.hidden = !visible;
  setGuideDismissed(globalThis.localStorage, !visible);
}
guideSteps.replaceChildren(
  ...GUIDE_STEPS.map((step, i) => {
    const li = document.createElement("li");
    li.dataset.step = String(i);
    const title = document.createElement("strong");
    title.textContent = step.title;
    const open = document.createElement("button");
    open.textContent = `Go to ${step.view[0].toUpperCase()}${step.view.slice(1)}`;
    open.addEventListener("click", () => go(step.view));
    li.append(title, ` ${step.text} `, open);
    return li;
  }),
);
app.progress.subscribe((p) => {
  const next = nextStep(p);
  for (const li of guideSteps.querySelectorAll<HTMLElement>("li")) {
    const i = Number(li.dataset.step);
    li.dataset.done = String(i < next);
    li.dataset.current = String(i === next);
  }
});
app.progress.set({});
guide.hidden = guideDismissed(globalThis.localStorage);
el("guide-dismiss").addEventListener("click", () => showGuide(false));
el("guide-show").addEventListener("click", () => showGuide(guide.hidden));

mountDrive(app);
const maps = mountMaps(app, go);
mountNavigate(app, go, maps.openMap);
mountSim(app);
void app.start();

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
// Keys pressed in the 3D viewer (same origin) stop the robot too.
viewer.addEventListener("load", () => {
  if (viewer.contentWindow) estopKeys(viewer.contentWindow);
});
