import { describe, expect, it } from "vitest";
import type { Schemas } from "../src/api/client";
import { RequestTracker, leaseView } from "../src/lease";

type Control = Schemas["ControlStatus"];

function control(over: Partial<Control> = {}): Control {
  return {
    mode: "idle",
    estop: false,
    lease_holder: null,
    lease_idle_seconds: null,
    lease_timeout_seconds: 30,
    request: null,
    command: { linear: 0, angular: 0 },
    commands_sent: 0,
    ...over,
  };
}
const you = (over: Partial<Schemas["OperatorView"]> = {}) => ({ name: "Ada", holds_lease: false, asked: false, ...over });

describe("who drives", () => {
  it("free: nobody drives, take control, anyone may drive (which takes the lease)", () => {
    const v = leaseView(control(), you(), false);
    expect(v.role).toBe("free");
    expect(v.driver).toBe("nobody drives");
    expect(v.action).toMatchObject({ message: "acquire", label: "Take control" });
    expect(v.canDrive).toBe(true);
    expect(v.watching).toBeNull();
    expect(v.asked).toBeNull();
  });
  it("the driver: you drive, release; the lapse shows when near", () => {
    const v = leaseView(control({ lease_holder: "Ada", lease_idle_seconds: 3 }), you({ holds_lease: true }), false);
    expect(v.role).toBe("driver");
    expect(v.driver).toBe("you drive");
    expect(v.action).toMatchObject({ message: "release", label: "Release" });
    expect(v.canDrive).toBe(true);
    const near = leaseView(control({ lease_holder: "Ada", lease_idle_seconds: 24.2 }), you({ holds_lease: true }), false);
    expect(near.driver).toBe("you drive · lapses in 6 s");
  });
  it("a watcher: read-only, with the driver's name, and may request control", () => {
    const v = leaseView(control({ lease_holder: "Bob", lease_idle_seconds: 1 }), you(), false);
    expect(v.role).toBe("watcher");
    expect(v.driver).toBe("Bob drives");
    expect(v.canDrive).toBe(false);
    expect(v.watching).toBe("watching — Bob drives");
    expect(v.action).toMatchObject({ message: "request", label: "Request control" });
  });
  it("the same name holding the lease is another operator unless you hold it", () => {
    const v = leaseView(control({ lease_holder: "Ada" }), you({ name: "Ada" }), false);
    expect(v.role).toBe("watcher");
    expect(v.driver).toBe("Ada drives");
  });
  it("a waiting request shows its countdown, and clicking withdraws it", () => {
    const c = control({ lease_holder: "Bob", request: { from: "Ada", seconds_left: 6.3 } });
    const v = leaseView(c, you(), true);
    expect(v.action.message).toBe("release");
    expect(v.action.label).toBe("Requested · 7 s");
    // Someone else's request is not this tab's.
    expect(leaseView(c, you(), false).action.message).toBe("request");
  });
  it("the driver is asked, with the countdown, when someone requests control", () => {
    const c = control({ lease_holder: "Ada", request: { from: "Bob", seconds_left: 8.1 } });
    const v = leaseView(c, you({ holds_lease: true, asked: true }), false);
    expect(v.asked).toEqual({ from: "Bob", secondsLeft: 8.1, text: "Bob asks for control (9 s)" });
    expect(leaseView(c, you(), false).asked).toBeNull();
  });
});

describe("the e-stop button", () => {
  it("engages for everyone", () => {
    for (const [c, y] of [
      [control(), you()],
      [control({ lease_holder: "Bob" }), you()],
      [control({ lease_holder: "Ada" }), you({ holds_lease: true })],
    ] as const) {
      expect(leaseView(c, y, false).estop).toMatchObject({ label: "STOP", action: "engage" });
    }
  });
  it("releases only for the driver; a free lease is taken by releasing", () => {
    expect(leaseView(control({ estop: true, lease_holder: "Ada" }), you({ holds_lease: true }), false).estop).toMatchObject({
      label: "RELEASE",
      action: "release",
    });
    expect(leaseView(control({ estop: true }), you(), false).estop).toMatchObject({
      label: "Take control & release",
      action: "release",
    });
    const watcher = leaseView(control({ estop: true, lease_holder: "Bob" }), you(), false).estop;
    expect(watcher.action).toBeNull();
    expect(watcher.title).toMatch(/Only Bob/);
  });
});

describe("a request for control", () => {
  const held = control({ lease_holder: "Bob" });
  const waiting = control({ lease_holder: "Bob", request: { from: "Ada", seconds_left: 9 } });
  it("waits through state messages sent before the server saw it, then until answered", () => {
    const r = new RequestTracker();
    r.sent();
    expect(r.update(held, you())).toBeNull();
    expect(r.waiting).toBe(true);
    expect(r.update(waiting, you())).toBeNull();
    expect(r.update(waiting, you())).toBeNull();
    expect(r.waiting).toBe(true);
  });
  it("ends granted when the lease comes", () => {
    const r = new RequestTracker();
    r.sent();
    r.update(waiting, you());
    expect(r.update(control({ lease_holder: "Ada" }), you({ holds_lease: true }))).toBe("granted");
    expect(r.waiting).toBe(false);
  });
  it("ends denied when the request is gone and the holder kept the lease", () => {
    const r = new RequestTracker();
    r.sent();
    r.update(waiting, you());
    expect(r.update(held, you())).toBe("denied");
    expect(r.waiting).toBe(false);
  });
  it("counts as never made when it never shows", () => {
    const r = new RequestTracker(3);
    r.sent();
    r.update(held, you());
    r.update(held, you());
    expect(r.waiting).toBe(true);
    r.update(held, you());
    expect(r.waiting).toBe(false);
  });
  it("is not this tab's unless this tab sent one", () => {
    const r = new RequestTracker();
    expect(r.update(waiting, you())).toBeNull();
    expect(r.waiting).toBe(false);
  });
});
