// Drive: live camera, keyboard and joystick teleop (the driver's; watchers see it read-only),
// settings, teach recording (off while the robot's data or the disk would spoil it).
import { App, drawImage, el, report, showAge, toast } from "../app";
import { formatVelocity, measuredSpeed } from "../freshness";
import { drivesFrom } from "../keys";
import { diskText, recordingBlocked } from "../status";
import type { KeyTarget } from "../keys";
import { TeleopLoop, isDriveKey, velocityFromJoystick, velocityFromKeys } from "../teleop";
import type { Limits, Velocity } from "../teleop";

export function mountDrive(app: App) {
  const canvas = el<HTMLCanvasElement>("drive-camera");
  app.camera.updates.subscribe(() => drawImage(canvas, app.camera.bitmap));
  showAge(app, app.camera, el("drive-camera-age"), "camera", canvas.parentElement ?? undefined);

  const speed = el<HTMLInputElement>("speed");
  const speedValue = el<HTMLOutputElement>("speed-value");
  speed.addEventListener("input", () => (speedValue.textContent = `${speed.value}%`));
  const limits = (): Limits => ({
    maxLinear: app.settings.value?.max_linear ?? 0.5,
    maxAngular: app.settings.value?.max_angular ?? 1.0,
  });
  /** Whether this page drives (it holds the lease, or nobody does); see the lease view below. */
  let canDrive = true;
  const shown = el("teleop-command");
  const shownLabel = el("teleop-label");
  const loop = new TeleopLoop((v: Velocity) => {
    shown.textContent = formatVelocity(v);
    app.live.send({ type: "teleop", linear: v.linear, angular: v.angular });
  });
  // What the robot does (its odometry), beside what it is told.
  const measured = el("measured-speed");
  const showMeasured = () => {
    const status = app.robot();
    measured.textContent = measuredSpeed(app.state.value?.robot.odometry?.velocity, status);
    measured.dataset.state = status.state;
  };
  app.state.subscribe(showMeasured);
  app.clock.subscribe(showMeasured);

  // Keyboard: the command follows the keys held (hold-to-drive); losing focus releases them all.
  const held = new Set<string>();
  let fast = false;
  const update = () => loop.set(velocityFromKeys(held, Number(speed.value) / 100, fast, limits()));
  window.addEventListener("keydown", (e) => {
    if (e.target instanceof Element && !drivesFrom(e.target as KeyTarget)) return;
    if (!canDrive) return;
    fast = e.shiftKey;
    if (isDriveKey(e.key)) {
      e.preventDefault();
      held.add(e.key.toLowerCase());
      update();
    }
  });
  window.addEventListener("keyup", (e) => {
    fast = e.shiftKey;
    held.delete(e.key.toLowerCase());
    if (canDrive) update();
  });
  window.addEventListener("blur", () => {
    held.clear();
    if (canDrive) update();
  });

  // Joystick (mouse and touch through pointer events); released = zero.
  const pad = el("joystick");
  const knob = pad.querySelector<HTMLElement>(".knob");
  let dragging = false;
  const move = (e: PointerEvent) => {
    const box = pad.getBoundingClientRect();
    const dx = ((e.clientX - box.left) / box.width) * 2 - 1;
    const dy = ((e.clientY - box.top) / box.height) * 2 - 1;
    const r = Math.max(1, Math.hypot(dx, dy));
    if (knob) knob.style.transform = `translate(${((dx / r) * box.width) / 2}px, ${((dy / r) * box.height) / 2}px)`;
    loop.set(velocityFromJoystick(dx, dy, Number(speed.value) / 100, limits()));
  };
  pad.addEventListener("pointerdown", (e) => {
    if (!canDrive) return;
    dragging = true;
    pad.setPointerCapture(e.pointerId);
    move(e);
  });
  pad.addEventListener("pointermove", (e) => dragging && move(e));
  const release = () => {
    if (!dragging) return;
    dragging = false;
    if (knob) knob.style.transform = "";
    loop.set({ linear: 0, angular: 0 });
  };
  pad.addEventListener("pointerup", release);
  pad.addEventListener("pointercancel", release);

  // Teleop is the driver's (or anyone's while nobody drives, taking control): watchers get it
  // read-only, and see what the robot is told instead of a command of their own.
  const watching = el("watching");
  app.lease.subscribe((v) => {
    if (!v) return;
    if (canDrive && !v.canDrive) {
      // Control went elsewhere: stop sending (the new driver's commands count now).
      held.clear();
      loop.cancel();
      if (knob) knob.style.transform = "";
      dragging = false;
    }
    if (!canDrive && v.canDrive) shown.textContent = formatVelocity({ linear: 0, angular: 0 });
    canDrive = v.canDrive;
    speed.disabled = !canDrive;
    pad.dataset.disabled = String(!canDrive);
    pad.setAttribute("aria-disabled", String(!canDrive));
    watching.hidden = v.watching === null;
    watching.textContent = v.watching ?? "";
    shownLabel.textContent = canDrive ? "commanded" : "robot told";
    shownLabel.title = canDrive ? "The command this page sends" : "The command the server sends the robot (the driver's)";
    const command = app.state.value?.control.command;
    if (!canDrive) shown.textContent = command ? formatVelocity(command) : "–";
  });

  // Limits and settings (speed limits apply to teleop and autonomy alike, on the server).
  const fields = {
    max_linear: el<HTMLInputElement>("set-max-linear"),
    max_angular: el<HTMLInputElement>("set-max-angular"),
    record_distance: el<HTMLInputElement>("set-record-distance"),
    record_angle_degrees: el<HTMLInputElement>("set-record-angle"),
    goal_tolerance: el<HTMLInputElement>("set-goal-tolerance"),
    lease_timeout_seconds: el<HTMLInputElement>("set-lease-timeout"),
  };
  const controller = el<HTMLSelectElement>("set-controller");
  const matcher = el<HTMLSelectElement>("set-matcher");
  app.settings.subscribe((s) => {
    if (!s) return;
    for (const [key, input] of Object.entries(fields)) input.value = String(s[key as keyof typeof fields]);
    controller.value = s.controller;
    matcher.value = s.matcher;
  });
  // Settings are the driver's to change too (the server takes a free lease for it).
  const save = el<HTMLButtonElement>("save-settings");
  const settingsNote = el("settings-note");
  app.lease.subscribe((v) => {
    if (!v) return;
    save.disabled = !v.canDrive;
    settingsNote.hidden = v.canDrive;
    settingsNote.textContent = v.canDrive ? "" : `${v.watching}: only the driver changes settings.`;
  });
  save.addEventListener("click", async () => {
    const patch: Record<string, number | string> = { controller: controller.value, matcher: matcher.value };
    for (const [key, input] of Object.entries(fields)) {
      const v = Number(input.value);
      if (input.value !== "" && Number.isFinite(v)) patch[key] = v;
    }
    try {
      app.settings.set(await app.api.put("/settings", patch));
      toast("settings saved");
    } catch (e) {
      report(e);
    }
  });

  // Teach recording.
  const record = el<HTMLButtonElement>("record");
  const name = el<HTMLInputElement>("recording-name");
  const status = el("recording-status");
  const blocked = el("record-blocked");
  const disk = el("disk");
  record.addEventListener("click", async () => {
    const running = app.state.value?.recording;
    try {
      if (running) {
        await app.api.post(`/recordings/${running.id}/stop`);
      } else {
        await app.api.post("/recordings", name.value.trim() ? { name: name.value.trim() } : {});
      }
    } catch (e) {
      report(e);
    }
  });
  app.state.subscribe((s) => {
    const r = s?.recording;
    record.textContent = r ? "Stop recording" : "Start recording";
    record.dataset.recording = String(Boolean(r));
    // A recording that cannot be trusted (two robots' data mixed) or stored does not start.
    const why = r ? null : recordingBlocked(s);
    record.disabled = why !== null;
    blocked.hidden = why === null;
    if (blocked.textContent !== (why ?? "")) blocked.textContent = why ?? "";
    disk.textContent = diskText(s?.storage);
    disk.dataset.problem = String(Boolean(s?.storage?.problem));
    status.textContent = r ? `● ${r.name}: ${r.frames} frames, ${r.route_length.toFixed(1)} m` : "not recording";
  });
}
