// The dashboard in a real headless Chromium (Debian's), driving a real server with its simulated
// robot: keyboard teleop moves the robot; a teach route is recorded from the Drive view; the map is
// built from the Maps view; a goal is clicked in a map frame; navigation reaches it; the 3D view
// draws the map. Screenshots go
// to $MNAV_ARTIFACTS (default ../target/browser-artifacts).
import { test } from "node:test";
import assert from "node:assert/strict";
import { spawn } from "node:child_process";
import { existsSync, mkdirSync, mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join, resolve } from "node:path";
import { chromium } from "playwright-core";

const root = resolve(import.meta.dirname, "../..");
const binary = process.env.MNAV_BINARY ?? join(root, "target/debug/mast3r-nav");
const browserPath = process.env.MNAV_CHROMIUM ?? "/usr/bin/chromium";
const artifacts = process.env.MNAV_ARTIFACTS ?? join(root, "target/browser-artifacts");

function startServer(data) {
  return new Promise((resolveStart, reject) => {
    const child = spawn(binary, ["serve", "--port", "0", "--zenoh-port", "0", "--compute", "cpu", "--data", data], {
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

async function until(what, timeoutMs, check) {
  const deadline = Date.now() + timeoutMs;
  for (;;) {
    const value = await check();
    if (value) return value;
    if (Date.now() > deadline) throw new Error(`timed out waiting for ${what}`);
    await new Promise((r) => setTimeout(r, 150));
  }
}

const available = existsSync(binary) && existsSync(browserPath);
if (!available && process.env.CI) {
  throw new Error(`browser test needs ${binary} (cargo test builds it) and ${browserPath} (apt-get install chromium)`);
}

test("an operator teaches, maps, clicks a goal and navigates from the dashboard", { skip: !available && "no binary or chromium here", timeout: 300_000 }, async () => {
  mkdirSync(artifacts, { recursive: true });
  const data = mkdtempSync(join(tmpdir(), "mnav-browser-"));
  const profile = mkdtempSync(join(tmpdir(), "mnav-chromium-"));
  const { child, url } = await startServer(data);
  const context = await chromium.launchPersistentContext(profile, {
    executablePath: browserPath,
    headless: true,
    viewport: { width: 1280, height: 900 },
    args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
      "--disable-component-update", "--disable-sync"],
  });
  try {
    const page = context.pages()[0] ?? (await context.newPage());
    const errors = [];
    page.on("pageerror", (e) => errors.push(e.message));
    await page.goto(url);
    await page.waitForSelector('#connection[data-state="open"]', { timeout: 20_000 });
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

    // Speed limits from the settings panel (the server clamps every command to them).
    await page.click(".settings summary");
    await page.fill("#set-max-linear", "0.4");
    await page.click("#save-settings");
    await until("the new limit", 5_000, async () => (await api(url, "/settings")).max_linear === 0.4);

    // Keyboard teleop, hold-to-drive: W held for 1.2 s moves the robot; releasing stops it.
    const start = (await api(url, "/sim")).pose;
    await page.locator("body").click({ position: { x: 5, y: 300 } });
    await page.keyboard.down("w");
    await page.waitForTimeout(1200);
    await page.keyboard.up("w");
    await page.waitForTimeout(500);
    const moved = (await api(url, "/sim")).pose;
    const distance = Math.hypot(moved[0] - start[0], moved[1] - start[1]);
    assert.ok(distance > 0.15, `W moved the robot ${distance.toFixed(2)} m`);
    await page.waitForTimeout(400);
    const rest = (await api(url, "/sim")).pose;
    assert.ok(Math.hypot(rest[0] - moved[0], rest[1] - moved[1]) < 0.02, "the robot stops when the key is released");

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
    assert.ok(recordings[0].frames >= 4, `recorded ${recordings[0].frames} frames (${recordingText})`);

    // Build the map from the Maps view and wait for its job.
    await page.click('.tabs button[data-view="maps"]');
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
    await page.waitForTimeout(1500);
    await page.screenshot({ path: join(artifacts, "4-navigating.png") });
    await page.waitForSelector('#nav-state[data-state="reached"]', { timeout: 180_000 });
    await page.screenshot({ path: join(artifacts, "5-reached.png") });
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
    assert.deepEqual(errors, [], "no errors in the page");
  } finally {
    await context.close();
    child.kill("SIGINT");
    rmSync(profile, { recursive: true, force: true });
    rmSync(data, { recursive: true, force: true });
  }
});
