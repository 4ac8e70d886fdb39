// The dashboard in a real headless Chromium (Debian's), driving a real server with its simulated
// robot: a first visit asks the operator's name, then shows the four-step guide and empty states
// that lead to the next step; a
// frozen server shows as stale (not "live"), a stopped one as disconnected; keyboard teleop moves
// the robot and the measured speed shows; Space and Escape engage the e-stop wherever the focus is
// (Space types in a text field), and the refusals that follow are one notice, clear of the e-stop;
// a second operator watches read-only, requests control, is denied, then granted; a teach route is
// recorded from the Drive view; the map is built from the Maps view; a goal is clicked in a map
// frame; navigation reaches it and a reload brings the run back; the 3D view draws the map. Two
// more servers: one with two robots on its topics and a full disk (warnings, recording off), one
// with a token (asked, and asked again when the server changes it). Screenshots go to
// $MNAV_ARTIFACTS (default ../target/browser-artifacts).
import { test } from "node:test";
import assert from "node:assert/strict";
import { spawn } from "node:child_process";
import { createServer } from "node:net";
import { existsSync, mkdirSync, mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join, resolve } from "node:path";
import { chromium } from "playwright-core";

const root = resolve(import.meta.dirname, "../..");
const binary = process.env.MNAV_BINARY ?? join(root, "target/debug/mast3r-nav");
const browserPath = process.env.MNAV_CHROMIUM ?? "/usr/bin/chromium";
const artifacts = process.env.MNAV_ARTIFACTS ?? join(root, "target/browser-artifacts");

/** Starts `mast3r-nav serve` (its own zenoh rendezvous unless `args` names one) on `port` (0: any). */
function startServer(data, args = [], port = 0) {
  const zenoh = args.includes("--zenoh-port") ? [] : ["--zenoh-port", "0"];
  return new Promise((resolveStart, reject) => {
    const child = spawn(binary, ["serve", "--port", String(port), ...zenoh, "--compute", "cpu", "--data", data, ...args], {
      stdio: ["ignore", "pipe", "inherit"],
    });
    let out = "";
    child.stdout.on("data", (chunk) => {
      out += chunk;
      const m = out.match(/MASt3R-Nav dashboard: (http:\/\/[^/\s]+)\//);
      if (m) resolveStart({ child, url: m[1] });
    });
    child.on("exit", (code) => reject(new Error(`server exited (${code}) before listening: ${out}`)));
  });
}

async function api(url, path, body) {
  const response = await fetch(`${url}/api/v1${path}`, body === undefined ? {} : {
    method: "POST",
    headers: { "content-type": "application/json" },
    body: JSON.stringify(body),
  });
  assert.ok(response.ok, `${path}: ${response.status} ${await response.clone().text()}`);
  return response.json();
}

const estopped = async (url) => (await api(url, "/control")).estop;

/** Whether two boxes (`getBoundingClientRect()`) overlap. */
const overlap = (a, b) => a.left < b.right && b.left < a.right && a.top < b.bottom && b.top < a.bottom;

async function until(what, timeoutMs, check) {
  const deadline = Date.now() + timeoutMs;
  for (;;) {
    const value = await check();
    if (value) return value;
    if (Date.now() > deadline) throw new Error(`timed out waiting for ${what}`);
    await new Promise((r) => setTimeout(r, 150));
  }
}

/** A free TCP port on loopback (for a zenoh rendezvous other processes join). */
function freePort() {
  return new Promise((resolvePort, reject) => {
    const probe = createServer();
    probe.once("error", reject);
    probe.listen(0, "127.0.0.1", () => {
      const { port } = probe.address();
      probe.close(() => resolvePort(port));
    });
  });
}

/** A headless Chromium with its own profile (its own localStorage: another operator). */
function launch(profile) {
  return chromium.launchPersistentContext(profile, {
    executablePath: browserPath,
    headless: true,
    viewport: { width: 1280, height: 900 },
    args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
      "--disable-component-update", "--disable-sync"],
  });
}

/** Answers the first visit's name dialog. */
async function giveName(page, name) {
  await page.waitForSelector("#name-dialog[open]", { timeout: 10_000 });
  assert.equal(await page.locator("#name-cancel").isVisible(), false, "a first visit cannot skip the name");
  await page.fill("#name-input", name);
  await page.click("#name-save");
  await page.waitForSelector("#name-dialog:not([open])", { state: "attached" });
}

const text = (page, selector) => page.evaluate((s) => document.querySelector(s)?.textContent ?? null, selector);

const available = existsSync(binary) && existsSync(browserPath);
if (!available && process.env.CI) {
  throw new Error(`browser test needs ${binary} (cargo test builds it) and ${browserPath} (apt-get install chromium)`);
}

test("an operator teaches, maps, clicks a goal and navigates from the dashboard", { skip: !available && "no binary or chromium here", timeout: 300_000 }, async () => {
  mkdirSync(artifacts, { recursive: true });
  const data = mkdtempSync(join(tmpdir(), "mnav-browser-"));
  const profile = mkdtempSync(join(tmpdir(), "mnav-chromium-"));
  const profileBob = mkdtempSync(join(tmpdir(), "mnav-chromium-"));
  const { child, url } = await startServer(data);
  const context = await launch(profile);
  let bobContext = null;
  try {
    const page = context.pages()[0] ?? (await context.newPage());
    const errors = [];
    page.on("pageerror", (e) => errors.push(e.message));
    // What the page sends: its WebSocket addresses, and the operator id on its control calls.
    const sockets = [];
    const controlCalls = [];
    page.on("websocket", (ws) => sockets.push(ws.url()));
    page.on("request", (r) => {
      if (r.url().includes("/api/v1/") && r.method() !== "GET") controlCalls.push({ call: `${r.method()} ${new URL(r.url()).pathname}`, id: r.headers()["x-client-id"] });
    });
    await page.goto(url);
    // A first visit asks the operator's name (before connecting: the name goes with the connection).
    await giveName(page, "Ada");
    await page.waitForSelector('#connection[data-state="open"]', { timeout: 20_000 });
    assert.equal(await text(page, "#operator"), "Ada");
    assert.equal(await text(page, "#driver"), "nobody drives");
    assert.equal(await text(page, "#lease-action"), "Take control");
    await page.waitForSelector('#robot-state[data-state="open"]', { timeout: 20_000 });
    // The server was started with --compute cpu: the header says so.
    await until("the compute backend in the header", 5_000, () =>
      page.evaluate(() => document.getElementById("compute").textContent === "compute: cpu"),
    );
    // The camera streams into the Drive view.
    await until("a camera frame on the canvas", 10_000, () =>
      page.evaluate(() => {
        const c = document.getElementById("drive-camera");
        const px = c.getContext("2d").getImageData(c.width / 2, c.height / 2, 1, 1).data;
        return px[3] > 0 && px[0] + px[1] + px[2] > 0;
      }),
    );
    await page.screenshot({ path: join(artifacts, "1-drive.png") });

    // A first visit: the guide gives the order of work, and the empty views lead to the step before.
    assert.equal(await page.locator("#guide").isVisible(), true, "the guide shows on a first visit");
    assert.equal(await page.locator("#guide-steps li").count(), 4);
    assert.match(await page.textContent("#guide-steps li[data-current=true]"), /Teach/);
    await page.click('.tabs button[data-view="maps"]');
    await page.waitForSelector("#recordings .empty");
    assert.match(await page.textContent("#recordings .empty"), /record a teach run first/);
    assert.match(await page.textContent("#maps .empty"), /record one first/);
    await page.click('.tabs button[data-view="navigate"]');
    assert.equal(await page.locator("#nav-empty").isVisible(), true);
    assert.match(await page.textContent("#nav-empty"), /pick a goal by clicking the goal object in a map frame/);
    await page.click('#nav-empty a[data-view="maps"]');
    await page.waitForSelector('#view-maps[data-active="true"]');
    await page.click('#recordings .empty a[data-view="drive"]');
    await page.waitForSelector('#view-drive[data-active="true"]');
    // Dismissed, it stays so across a reload; the Guide button brings it back.
    await page.click("#guide-dismiss");
    assert.equal(await page.locator("#guide").isVisible(), false);
    await page.reload();
    await page.waitForSelector('#connection[data-state="open"]', { timeout: 20_000 });
    assert.equal(await page.locator("#guide").isVisible(), false, "the dismissed guide stays dismissed");
    assert.equal(await page.locator("#name-dialog").isVisible(), false, "the name is asked once");
    assert.equal(await text(page, "#operator"), "Ada");
    await page.click("#guide-show");
    assert.equal(await page.locator("#guide").isVisible(), true);
    await page.click("#guide-dismiss");

    // Fresh data says so: the robot is live by its odometry, the camera frame shows its age.
    await page.waitForSelector('#robot-state[data-state="open"]', { timeout: 10_000 });
    assert.match(await page.textContent("#robot-state"), /live/);
    await until("a fresh camera age", 5_000, () =>
      page.evaluate(() => {
        const badge = document.getElementById("drive-camera-age");
        return badge.dataset.stale === "false" && /^camera \d+\.\d s$/.test(badge.textContent);
      }),
    );
    // A frozen server (no heartbeat for over 1 s) is stale, not "connected", "live" over a frozen image.
    child.kill("SIGSTOP");
    try {
      await page.waitForSelector('#connection[data-state="stale"]', { timeout: 3_000 });
      await page.waitForTimeout(1_500);
      const frozen = await page.evaluate(() => ({
        connection: document.getElementById("connection").textContent,
        robot: document.getElementById("robot-state").textContent,
        robotState: document.getElementById("robot-state").dataset.state,
        camera: document.getElementById("drive-camera-age").textContent,
        cameraStale: document.getElementById("drive-camera-age").dataset.stale,
      }));
      await page.screenshot({ path: join(artifacts, "1-frozen.png") });
      assert.match(frozen.connection, /stale/, JSON.stringify(frozen));
      assert.doesNotMatch(frozen.robot, /live/, JSON.stringify(frozen));
      assert.notEqual(frozen.robotState, "open");
      assert.match(frozen.camera, /^camera stale \d+\.\d s$/, JSON.stringify(frozen));
      assert.equal(frozen.cameraStale, "true");
    } finally {
      child.kill("SIGCONT");
    }
    await page.waitForSelector('#connection[data-state="open"]', { timeout: 10_000 });
    await page.waitForSelector('#robot-state[data-state="open"]', { timeout: 10_000 });

    // Speed limits from the settings panel (the server clamps every command to them), and how long
    // the control lease lasts without input.
    await page.click(".settings summary");
    assert.equal(await page.inputValue("#set-lease-timeout"), "30");
    await page.fill("#set-max-linear", "0.4");
    await page.fill("#set-lease-timeout", "45");
    await page.click("#save-settings");
    await until("the new limit", 5_000, async () => (await api(url, "/settings")).max_linear === 0.4);
    assert.equal((await api(url, "/settings")).lease_timeout_seconds, 45);
    await until("the new lease timeout", 3_000, async () => (await api(url, "/control")).lease_timeout_seconds === 45);

    // Keyboard teleop, hold-to-drive: W held for 1.2 s moves the robot; releasing stops it.
    const start = (await api(url, "/sim")).pose;
    await page.locator("body").click({ position: { x: 5, y: 300 } });
    await page.keyboard.down("w");
    await page.waitForTimeout(900);
    // The measured speed (odometry) shows beside the commanded one.
    const speeds = await page.evaluate(() => ({
      commanded: document.getElementById("teleop-command").textContent,
      measured: document.getElementById("measured-speed").textContent,
    }));
    await page.waitForTimeout(300);
    await page.keyboard.up("w");
    assert.ok(Number.parseFloat(speeds.commanded) > 0.05, JSON.stringify(speeds));
    assert.match(speeds.measured, /^\d+\.\d\d m\/s · -?\d+\.\d\d rad\/s$/, JSON.stringify(speeds));
    assert.ok(Number.parseFloat(speeds.measured) > 0.05, `measured while driving: ${JSON.stringify(speeds)}`);
    await page.waitForTimeout(500);
    const moved = (await api(url, "/sim")).pose;
    const distance = Math.hypot(moved[0] - start[0], moved[1] - start[1]);
    assert.ok(distance > 0.15, `W moved the robot ${distance.toFixed(2)} m`);
    await page.waitForTimeout(400);
    const rest = (await api(url, "/sim")).pose;
    assert.ok(Math.hypot(rest[0] - moved[0], rest[1] - moved[1]) < 0.02, "the robot stops when the key is released");
    // Driving took the control lease, under the operator's name, and the top bar says so.
    assert.equal((await api(url, "/control")).lease_holder, "Ada");
    await until("you drive in the top bar", 3_000, async () => /^you drive/.test(await text(page, "#driver")));
    assert.equal(await text(page, "#lease-action"), "Release");

    // Space engages the e-stop with any control focused, and a focused button is not clicked by it.
    assert.equal(await estopped(url), false);
    await page.focus("#speed");
    await page.keyboard.press("Space");
    await until("the e-stop by Space on the slider", 3_000, () => estopped(url));
    assert.equal(await page.inputValue("#speed"), "50", "Space did not move the slider");
    await page.waitForSelector('#estop[data-engaged="true"]');
    await page.click("#estop");
    await until("the e-stop released by its button", 3_000, async () => !(await estopped(url)));
    await page.waitForSelector('#estop[data-engaged="false"]');
    await page.focus('.tabs button[data-view="maps"]');
    await page.keyboard.press("Space");
    await until("the e-stop by Space on a tab button", 3_000, () => estopped(url));
    assert.equal(await page.getAttribute("#view-drive", "data-active"), "true", "Space did not click the focused tab");
    // Space on the focused RELEASE button does not release it.
    await page.waitForSelector('#estop[data-engaged="true"]');
    await page.focus("#estop");
    await page.keyboard.press("Space");
    await page.waitForTimeout(500);
    assert.equal(await estopped(url), true, "Space on RELEASE kept the e-stop engaged");
    await page.click("#estop");
    await until("the e-stop released", 3_000, async () => !(await estopped(url)));
    // In a text field Space types; Escape still stops.
    await page.focus("#recording-name");
    await page.keyboard.type("a b");
    await page.waitForTimeout(300);
    assert.equal(await page.inputValue("#recording-name"), "a b");
    assert.equal(await estopped(url), false, "Space typed in the text field");
    await page.keyboard.press("Escape");
    await until("the e-stop by Escape in a text field", 3_000, () => estopped(url));
    await page.fill("#recording-name", "");

    // Driving into the engaged e-stop: each refused command is a reply, but one notice says so,
    // with its count, and no notice covers the e-stop button.
    await page.waitForSelector('#estop[data-engaged="true"]');
    await page.locator("body").click({ position: { x: 5, y: 300 } });
    await page.keyboard.down("w");
    await page.waitForTimeout(2_500);
    const notices = await page.evaluate(() => {
      const estop = document.getElementById("estop").getBoundingClientRect().toJSON();
      const toasts = [...document.querySelectorAll("#toasts .toast")].map((t) => ({
        text: t.textContent,
        count: Number(t.dataset.count),
        box: t.getBoundingClientRect().toJSON(),
      }));
      return { estop, toasts };
    });
    await page.screenshot({ path: join(artifacts, "1-estop-notices.png") });
    await page.keyboard.up("w");
    assert.ok(notices.toasts.length >= 1 && notices.toasts.length <= 3, JSON.stringify(notices));
    const refusals = notices.toasts.filter((t) => /emergency stop/i.test(t.text) && t.count > 5);
    assert.equal(refusals.length, 1, `one counted notice for the refusals: ${JSON.stringify(notices)}`);
    for (const t of notices.toasts) assert.ok(!overlap(t.box, notices.estop), `a notice covers the e-stop: ${JSON.stringify(notices)}`);
    await page.click("#estop");
    await until("the e-stop released", 3_000, async () => !(await estopped(url)));

    // A second operator (another browser, so another name) watches: Ada drives, and Bob's
    // controls are read-only but for the e-stop.
    bobContext = await launch(profileBob);
    const bob = bobContext.pages()[0] ?? (await bobContext.newPage());
    bob.on("pageerror", (e) => errors.push(`Bob's page: ${e.message}`));
    await bob.goto(url);
    await giveName(bob, "Bob");
    await bob.waitForSelector('#connection[data-state="open"]', { timeout: 20_000 });
    await until("Ada drives, on Bob's page", 5_000, async () => (await text(bob, "#driver")) === "Ada drives");
    const watched = await bob.evaluate(() => ({
      action: document.getElementById("lease-action").textContent,
      speed: document.getElementById("speed").disabled,
      joystick: document.getElementById("joystick").dataset.disabled,
      watching: document.getElementById("watching").hidden ? null : document.getElementById("watching").textContent,
      label: document.getElementById("teleop-label").textContent,
      estop: document.getElementById("estop").textContent,
      estopDisabled: document.getElementById("estop").disabled,
      save: document.getElementById("save-settings").disabled,
    }));
    assert.deepEqual(watched, {
      action: "Request control",
      speed: true,
      joystick: "true",
      watching: "watching — Ada drives",
      label: "robot told",
      estop: "STOP",
      estopDisabled: false,
      save: true,
    });
    await bob.screenshot({ path: join(artifacts, "1-watcher.png") });
    // Bob's keys do not drive (nothing is sent: no refusals either).
    const beforeBob = (await api(url, "/sim")).pose;
    await bob.locator("body").click({ position: { x: 5, y: 300 } });
    await bob.keyboard.down("w");
    await bob.waitForTimeout(800);
    await bob.keyboard.up("w");
    await bob.waitForTimeout(300);
    const afterBob = (await api(url, "/sim")).pose;
    assert.ok(Math.hypot(afterBob[0] - beforeBob[0], afterBob[1] - beforeBob[1]) < 0.02, "a watcher's keys did not move the robot");
    assert.equal(await bob.locator("#toasts .toast.error").count(), 0, "a watcher's keys sent nothing to refuse");
    // Bob requests control: his button counts down, Ada is asked, and denies.
    await bob.click("#lease-action");
    await until("Bob's request counting down", 5_000, async () => /^Requested · \d+ s$/.test(await text(bob, "#lease-action")));
    await page.waitForSelector("#ask:not([hidden])", { timeout: 5_000 });
    assert.match(await text(page, "#ask-text"), /^Bob asks for control \(\d+ s\)$/);
    await page.screenshot({ path: join(artifacts, "1-asked.png") });
    await page.click("#ask-deny");
    await until("the request denied", 5_000, async () => (await text(bob, "#lease-action")) === "Request control");
    assert.equal((await api(url, "/control")).lease_holder, "Ada");
    assert.equal((await api(url, "/control")).request ?? null, null);
    // Asked again, Ada grants: Bob drives and Ada watches.
    await bob.click("#lease-action");
    await page.waitForSelector("#ask:not([hidden])", { timeout: 5_000 });
    await page.click("#ask-grant");
    await until("Bob drives", 5_000, async () => /^you drive/.test(await text(bob, "#driver")));
    await until("Ada watches", 5_000, async () => (await text(page, "#driver")) === "Bob drives");
    assert.equal((await api(url, "/control")).lease_holder, "Bob");
    assert.equal(await page.locator("#speed").isDisabled(), true);
    assert.equal(await text(page, "#watching"), "watching — Bob drives");
    assert.equal(await text(bob, "#lease-action"), "Release");
    assert.equal(await bob.locator("#speed").isDisabled(), false);
    // A watcher may engage the e-stop; only the driver releases it.
    await page.click("#estop");
    await until("the e-stop engaged by a watcher", 3_000, () => estopped(url));
    await until("a watcher's e-stop button that cannot release", 3_000, () =>
      page.evaluate(() => {
        const b = document.getElementById("estop");
        return b.textContent === "STOPPED" && b.disabled;
      }),
    );
    await until("the driver's RELEASE", 3_000, async () => (await text(bob, "#estop")) === "RELEASE");
    await bob.click("#estop");
    await until("the e-stop released by the driver", 3_000, async () => !(await estopped(url)));
    // Bob gives control up: free, Ada may take it.
    await bob.click("#lease-action");
    await until("nobody drives", 5_000, async () => (await text(page, "#driver")) === "nobody drives");
    assert.equal(await text(page, "#lease-action"), "Take control");
    assert.equal(await page.locator("#speed").isDisabled(), false, "nobody drives: anyone may");
    await page.click("#lease-action");
    await until("Ada drives again", 5_000, async () => /^you drive/.test(await text(page, "#driver")));
    await until("Ada drives, on Bob's page", 5_000, async () => (await text(bob, "#driver")) === "Ada drives");
    // Free again, an engaged e-stop is released by taking control.
    await page.click("#lease-action");
    await until("nobody drives", 5_000, async () => (await api(url, "/control")).lease_holder == null);
    await bob.click("#estop");
    await until("the e-stop engaged", 3_000, () => estopped(url));
    await until("Take control & release", 3_000, async () => (await text(page, "#estop")) === "Take control & release");
    await page.click("#estop");
    await until("the e-stop released", 3_000, async () => !(await estopped(url)));
    assert.equal((await api(url, "/control")).lease_holder, "Ada");
    await bobContext.close();
    bobContext = null;

    // Back to the start (the page holds the control lease now, so through its button), then record
    // a teach route: 2 m straight ahead.
    await page.click('.tabs button[data-view="sim"]');
    await page.click("#sim-reset");
    await until("the robot at its start", 10_000, async () => {
      const p = (await api(url, "/sim")).pose;
      return Math.hypot(p[0] - start[0], p[1] - start[1]) < 0.05;
    });
    await page.click('.tabs button[data-view="drive"]');
    await page.fill("#recording-name", "browser teach");
    await page.click("#record");
    await page.waitForSelector('#record[data-recording="true"]');
    await page.locator("body").click({ position: { x: 5, y: 300 } });
    // Shift: full speed (the 0.4 m/s limit).
    await page.keyboard.down("Shift");
    await page.keyboard.down("w");
    await page.waitForTimeout(4500);
    await page.keyboard.up("w");
    await page.keyboard.up("Shift");
    await page.waitForTimeout(300);
    const recordingText = await page.textContent("#recording-status");
    await page.screenshot({ path: join(artifacts, "2-recording.png") });
    await page.click("#record");
    await page.waitForSelector('#record[data-recording="false"]');
    const recordings = await api(url, "/recordings");
    assert.equal(recordings.length, 1);
    // The guide moves on to the next step, and the Maps list no longer sends the operator back.
    await until("the guide at its second step", 5_000, () =>
      page.evaluate(() => /Build a map/.test(document.querySelector("#guide-steps li[data-current=true]")?.textContent ?? "")),
    );
    assert.ok(recordings[0].frames >= 4, `recorded ${recordings[0].frames} frames (${recordingText})`);

    // Build the map from the Maps view and wait for its job.
    await page.click('.tabs button[data-view="maps"]');
    await page.waitForSelector(`[data-testid="build-${recordings[0].id}"]`);
    assert.equal(await page.locator("#recordings .empty").count(), 0);
    await page.click(`[data-testid="build-${recordings[0].id}"]`);
    await page.waitForSelector('[data-testid^="job-"][data-state="done"]', { timeout: 60_000 });
    const maps = await until("the map in the list", 10_000, async () => {
      const list = await api(url, "/maps");
      return list.length ? list : null;
    });
    await page.click(`[data-testid="open-map-${maps[0].id}"]`);
    await page.waitForFunction(() => document.getElementById("frame-image").naturalWidth > 0);

    // Click the floor in the middle of the last frame's lower half.
    const image = page.locator("#frame-image");
    const box = await image.boundingBox();
    const natural = await page.evaluate(() => {
      const i = document.getElementById("frame-image");
      return { w: i.naturalWidth, h: i.naturalHeight };
    });
    await page.fill("#goal-name", "end of the route");
    await image.click({ position: { x: (160 / natural.w) * box.width, y: (190 / natural.h) * box.height } });
    await page.waitForFunction(() => document.getElementById("goal-mask").complete && document.getElementById("goal-mask").naturalWidth > 0);
    const goals = await api(url, `/maps/${maps[0].id}/goals`);
    assert.equal(goals.length, 1);
    assert.ok(goals[0].reachable_nodes > 0);
    await page.screenshot({ path: join(artifacts, "3-goal.png") });

    // Robot back to the start (Simulation view), then navigate from the goal's button.
    await page.click('.tabs button[data-view="sim"]');
    await page.click("#sim-reset");
    await until("the robot at its start", 10_000, async () => {
      const p = (await api(url, "/sim")).pose;
      return Math.hypot(p[0] - start[0], p[1] - start[1]) < 0.05;
    });
    await page.click('.tabs button[data-view="maps"]');
    await page.click(`[data-testid="navigate-${goals[0].id}"]`);
    await page.waitForSelector('#view-navigate[data-active="true"]');
    await page.waitForSelector('#nav-state[data-state="running"]', { timeout: 20_000 });
    assert.equal(await page.locator("#nav-empty").isVisible(), false, "no empty state with a goal");
    // The costmap shows its age while navigating.
    await page.waitForSelector("#nav-costmap-age:not([hidden])", { timeout: 5_000 });
    await until("a costmap age", 10_000, () =>
      page.evaluate(() => /^costmap (stale )?\d+(\.\d)? (s|min)$/.test(document.getElementById("nav-costmap-age").textContent)),
    );
    await page.waitForTimeout(1500);
    await page.screenshot({ path: join(artifacts, "4-navigating.png") });
    await page.waitForSelector('#nav-state[data-state="reached"]', { timeout: 180_000 });
    await page.screenshot({ path: join(artifacts, "5-reached.png") });
    assert.equal(await text(page, "#nav-goal-current"), "goal: end of the route");
    // A reload brings the run back: its goal by name, its map's goals, its cost to go.
    const served = await api(url, "/navigation/history");
    assert.ok(served.length >= 2 && served.every((p) => p.t > 1e9 && p.cost >= 0), `history: ${JSON.stringify(served.slice(0, 3))}`);
    await page.reload();
    await page.waitForSelector('#connection[data-state="open"]', { timeout: 20_000 });
    await page.waitForSelector('#view-navigate[data-active="true"]');
    await until("the goal by name after a reload", 10_000, async () => (await text(page, "#nav-goal-current")) === "goal: end of the route");
    await until("the map's goals after a reload", 10_000, () =>
      page.evaluate((id) => {
        const select = document.getElementById("nav-goal");
        return !select.hidden && select.options.length === 1 && select.value === String(id);
      }, goals[0].id),
    );
    assert.equal(await page.locator("#nav-empty").isVisible(), false);
    await until("the cost-to-go plot after a reload", 10_000, async () => Number(await page.getAttribute("#plot", "data-points")) >= 2);
    assert.equal(await page.getAttribute("#nav-state", "data-state"), "reached");
    await page.screenshot({ path: join(artifacts, "5-reloaded.png") });
    await page.click('.tabs button[data-view="sim"]');
    await page.waitForTimeout(400);
    await page.screenshot({ path: join(artifacts, "6-floorplan.png") });
    // The 3D view draws the map's frames, its graph and the robot through meshcat's protocol.
    await page.click('.tabs button[data-view="3d"]');
    const viewer = await until("the 3D viewer page", 10_000, () => page.frames().find((f) => f.url().includes("/meshcat/viewer.html")));
    await viewer.waitForFunction(
      (expected) => window.viewer && window.viewer.num_messages_received >= expected,
      maps[0].frames + 3,
      { timeout: 30_000 },
    );
    await page.waitForTimeout(800);
    await page.screenshot({ path: join(artifacts, "7-3d.png") });
    const sim = await api(url, "/sim");
    const toGoal = Math.hypot(sim.pose[0] - sim.goal[0], sim.pose[1] - sim.goal[1]);
    assert.ok(toGoal < 1.5, `ground truth: ${toGoal.toFixed(2)} m from the goal`);
    // The server gone: disconnected, and the robot not live.
    await page.click('.tabs button[data-view="drive"]');
    const exited = new Promise((r) => child.once("exit", r));
    child.kill("SIGINT");
    await exited;
    await page.waitForSelector('#connection[data-state="closed"]', { timeout: 10_000 });
    assert.match(await page.textContent("#connection"), /disconnected/);
    assert.doesNotMatch(await page.textContent("#robot-state"), /live/);
    assert.notEqual(await page.getAttribute("#robot-state", "data-state"), "open");
    await page.screenshot({ path: join(artifacts, "8-disconnected.png") });
    assert.deepEqual(errors, [], "no errors in the page");
    // The page connected by name and let the server choose its id; every control call named it.
    assert.ok(sockets.length >= 2, JSON.stringify(sockets));
    for (const s of sockets.filter((s) => s.includes("/api/v1/ws"))) {
      const q = new URL(s).searchParams;
      assert.equal(q.get("name"), "Ada", s);
      assert.equal(q.has("client"), false, s);
    }
    assert.ok(controlCalls.length > 10, JSON.stringify(controlCalls));
    for (const c of controlCalls) assert.match(c.id ?? "", /^[0-9a-f]{32}$/, `${c.call} without the hello's id`);
  } finally {
    await bobContext?.close();
    await context.close();
    child.kill("SIGINT");
    rmSync(profile, { recursive: true, force: true });
    rmSync(profileBob, { recursive: true, force: true });
    rmSync(data, { recursive: true, force: true });
  }
});

test("two robots on the topics and a full disk: a red banner, and recording stays off", { skip: !available && "no binary or chromium here", timeout: 120_000 }, async () => {
  mkdirSync(artifacts, { recursive: true });
  const data = mkdtempSync(join(tmpdir(), "mnav-browser-"));
  const profile = mkdtempSync(join(tmpdir(), "mnav-chromium-"));
  const zenohPort = await freePort();
  // A server for a robot on zenoh that wants more free disk than any disk has (1 EiB), and two
  // simulated robots publishing on the same topics.
  const { child, url } = await startServer(data, ["--robot", "zenoh", "--zenoh-port", String(zenohPort), "--min-free-mib", String(2 ** 40)]);
  const robots = [1, 2].map((seed) =>
    spawn(binary, ["sim-robot", "--zenoh-port", String(zenohPort), "--for", "100s", "--no-raw", "--scene", `procedural:${seed}:small`], {
      stdio: ["ignore", "ignore", "inherit"],
    }),
  );
  const context = await launch(profile);
  try {
    const page = context.pages()[0] ?? (await context.newPage());
    const errors = [];
    page.on("pageerror", (e) => errors.push(e.message));
    await page.goto(url);
    await giveName(page, "Eve");
    await page.waitForSelector('#connection[data-state="open"]', { timeout: 20_000 });
    await page.waitForSelector("#warnings:not([hidden])", { timeout: 20_000 });
    assert.match(await text(page, "#warnings-list"), /more than one robot publishes on .*\/odom \(2 publishers\)/);
    const banner = await page.evaluate(() => getComputedStyle(document.getElementById("warnings")).backgroundColor);
    assert.equal(banner, "rgb(209, 36, 47)", "the banner is red");
    const drive = await page.evaluate(() => ({
      disabled: document.getElementById("record").disabled,
      blocked: document.getElementById("record-blocked").hidden ? null : document.getElementById("record-blocked").textContent,
      disk: document.getElementById("disk").textContent,
    }));
    await page.screenshot({ path: join(artifacts, "9-two-robots.png") });
    assert.equal(drive.disabled, true, JSON.stringify(drive));
    assert.match(drive.blocked ?? "", /^Recording is off: more than one robot publishes/, JSON.stringify(drive));
    assert.match(drive.disk, /^disk: \d+(\.\d)? (B|KiB|MiB|GiB|TiB|PiB) free \(recordings need 1024 PiB\)$/, JSON.stringify(drive));
    const conflict = await fetch(`${url}/api/v1/recordings`, { method: "POST" });
    assert.equal(conflict.status, 409, "a recording with two publishers is refused");
    assert.match((await conflict.json()).reason, /publish/);

    // One robot gone: the banner goes (the publishers heard in the last 2 s), but the disk still
    // keeps recording off, and says why.
    robots[1].kill("SIGINT");
    await page.waitForSelector("#warnings[hidden]", { state: "attached", timeout: 15_000 });
    await until("recording off for the disk alone", 5_000, async () => {
      const why = await text(page, "#record-blocked");
      return /^Recording is off: /.test(why) && !/publish/.test(why);
    });
    assert.equal(await page.locator("#record").isDisabled(), true);
    assert.equal(await page.getAttribute("#disk", "data-problem"), "true");
    await page.screenshot({ path: join(artifacts, "9-disk.png") });
    const full = await fetch(`${url}/api/v1/recordings`, { method: "POST" });
    assert.equal(full.status, 507, "a recording without room on the disk is refused");
    assert.equal((await full.json()).error, "insufficient_storage");
    assert.deepEqual(errors, [], "no errors in the page");
  } finally {
    await context.close();
    for (const r of robots) r.kill("SIGINT");
    child.kill("SIGINT");
    rmSync(profile, { recursive: true, force: true });
    rmSync(data, { recursive: true, force: true });
  }
});

test("a server with a token: the page asks for it once per tab, and again when it is refused", { skip: !available && "no binary or chromium here", timeout: 120_000 }, async () => {
  mkdirSync(artifacts, { recursive: true });
  const data = mkdtempSync(join(tmpdir(), "mnav-browser-"));
  const profile = mkdtempSync(join(tmpdir(), "mnav-chromium-"));
  const first = "first-token-0123456789";
  const second = "second-token-9876543210";
  let { child, url } = await startServer(data, ["--token", first]);
  const port = Number(new URL(url).port);
  const context = await launch(profile);
  try {
    const page = context.pages()[0] ?? (await context.newPage());
    const errors = [];
    page.on("pageerror", (e) => errors.push(e.message));
    const sockets = [];
    page.on("websocket", (ws) => sockets.push(ws.url()));
    assert.equal((await (await fetch(`${url}/api/v1/health`)).json()).token_required, true);
    // The page itself loads without the token; then it asks (before the name: nothing works without it).
    await page.goto(url);
    await page.waitForSelector("#token-dialog[open]", { timeout: 10_000 });
    await page.fill("#token-input", "wrong-token-wrong-token");
    await page.click("#token-submit");
    await page.waitForSelector("#token-error:not([hidden])");
    assert.match(await text(page, "#token-error"), /refused/);
    assert.equal(await page.locator("#token-dialog").isVisible(), true, "a refused token is asked again");
    await page.fill("#token-input", first);
    await page.click("#token-submit");
    await giveName(page, "Cy");
    await page.waitForSelector('#connection[data-state="open"]', { timeout: 20_000 });
    assert.equal(await page.evaluate(() => sessionStorage.getItem("mnav-token")), first);
    assert.equal(await page.evaluate(() => localStorage.getItem("mnav-token")), null, "the token is kept for this tab only");
    const ws = new URL(sockets.find((s) => s.includes("/api/v1/ws")));
    assert.equal(ws.searchParams.get("token"), first);
    assert.equal(ws.searchParams.get("name"), "Cy");
    // REST with it: the settings loaded, the floor plan image (a ?token= address) drew, a control call works.
    await until("the settings", 5_000, async () => (await page.inputValue("#set-max-linear")) !== "");
    await page.click('.tabs button[data-view="sim"]');
    await until("the floor plan drawn", 10_000, () =>
      page.evaluate(() => {
        const c = document.getElementById("floorplan");
        const px = c.getContext("2d").getImageData(c.width / 2, c.height / 2, 1, 1).data;
        return px[3] > 0;
      }),
    );
    await page.click("#sim-reset");
    await page.waitForTimeout(500);
    assert.equal(await page.locator("#toasts .toast.error").count(), 0, await text(page, "#toasts"));
    // The 3D viewer's own WebSocket carries the tab's token too.
    await page.click('.tabs button[data-view="3d"]');
    const viewer = await until("the 3D viewer page", 10_000, () => page.frames().find((f) => f.url().includes("/meshcat/viewer.html")));
    await viewer.waitForFunction(() => window.viewer?.connection?.readyState === 1, null, { timeout: 10_000 });
    assert.match(await viewer.evaluate(() => window.viewer.connection.url), new RegExp(`token=${first}`));
    // A reload keeps it (same tab).
    await page.reload();
    await page.waitForSelector('#connection[data-state="open"]', { timeout: 20_000 });
    assert.equal(await page.locator("#token-dialog").isVisible(), false);

    // The server comes back with another token: the page's is refused, so it asks again.
    const exited = new Promise((r) => child.once("exit", r));
    child.kill("SIGINT");
    await exited;
    ({ child, url } = await startServer(data, ["--token", second], port));
    await page.waitForSelector("#token-dialog[open]", { timeout: 20_000 });
    await page.screenshot({ path: join(artifacts, "10-token-again.png") });
    await page.fill("#token-input", second);
    await page.click("#token-submit");
    await page.waitForSelector('#connection[data-state="open"]', { timeout: 20_000 });
    assert.equal(await page.evaluate(() => sessionStorage.getItem("mnav-token")), second);
    assert.equal(await page.locator("#name-dialog").isVisible(), false, "the name is kept");
    assert.deepEqual(errors, [], "no errors in the page");
  } finally {
    await context.close();
    child.kill("SIGINT");
    rmSync(profile, { recursive: true, force: true });
    rmSync(data, { recursive: true, force: true });
  }
});
