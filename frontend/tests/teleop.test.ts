import { describe, expect, it, vi } from "vitest";
import { TeleopLoop, isDriveKey, velocityFromJoystick, velocityFromKeys } from "../src/teleop";

const limits = { maxLinear: 0.5, maxAngular: 1.0 };

describe("keyboard teleop", () => {
  it("drives forward, turns left and right, scaled by speed", () => {
    expect(velocityFromKeys(new Set(["w"]), 0.5, false, limits)).toEqual({ linear: 0.25, angular: 0 });
    expect(velocityFromKeys(new Set(["arrowleft"]), 1, false, limits)).toEqual({ linear: 0, angular: 1 });
    expect(velocityFromKeys(new Set(["d"]), 1, false, limits)).toEqual({ linear: 0, angular: -1 });
    expect(velocityFromKeys(new Set(["w", "s"]), 1, false, limits)).toEqual({ linear: 0, angular: 0 });
    expect(velocityFromKeys(new Set(), 1, false, limits)).toEqual({ linear: 0, angular: 0 });
  });
  it("Shift is full speed; reversing keeps the car-like turn sense", () => {
    expect(velocityFromKeys(new Set(["w"]), 0.1, true, limits).linear).toBe(0.5);
    const back = velocityFromKeys(new Set(["s", "a"]), 1, false, limits);
    expect(back.linear).toBe(-0.5);
    expect(back.angular).toBe(-1);
  });
  it("knows its keys", () => {
    expect(isDriveKey("ArrowUp")).toBe(true);
    expect(isDriveKey("W")).toBe(true);
    expect(isDriveKey("x")).toBe(false);
  });
});

describe("joystick teleop", () => {
  it("up is forward, left turns left, with a dead zone and a unit cap", () => {
    expect(velocityFromJoystick(0, -1, 1, limits)).toEqual({ linear: 0.5, angular: 0 });
    expect(velocityFromJoystick(-1, 0, 1, limits)).toEqual({ linear: 0, angular: 1 });
    expect(velocityFromJoystick(0.02, 0.03, 1, limits)).toEqual({ linear: 0, angular: 0 });
    const corner = velocityFromJoystick(-2, -2, 1, limits);
    expect(Math.hypot(corner.linear / 0.5, corner.angular / 1)).toBeCloseTo(1, 6);
  });
});

describe("the teleop loop", () => {
  it("repeats the command while active and sends one zero when released", () => {
    vi.useFakeTimers();
    const sent: Array<{ linear: number; angular: number }> = [];
    const loop = new TeleopLoop((v) => sent.push(v), 50);
    loop.set({ linear: 0.2, angular: 0 });
    vi.advanceTimersByTime(205);
    expect(sent.length).toBe(5);
    loop.set({ linear: 0.3, angular: 0 });
    vi.advanceTimersByTime(50);
    expect(sent[sent.length - 1].linear).toBe(0.3);
    loop.set({ linear: 0, angular: 0 });
    const count = sent.length;
    expect(sent[count - 1]).toEqual({ linear: 0, angular: 0 });
    vi.advanceTimersByTime(500);
    expect(sent.length).toBe(count);
    expect(loop.active).toBe(false);
    vi.useRealTimers();
  });
  it("stops without a zero when this page no longer drives (another operator's commands count)", () => {
    vi.useFakeTimers();
    const sent: Array<{ linear: number; angular: number }> = [];
    const loop = new TeleopLoop((v) => sent.push(v), 50);
    loop.set({ linear: 0.2, angular: 0 });
    vi.advanceTimersByTime(120);
    const count = sent.length;
    loop.cancel();
    vi.advanceTimersByTime(500);
    expect(sent.length).toBe(count);
    expect(sent.every((v) => v.linear === 0.2)).toBe(true);
    expect(loop.active).toBe(false);
    // Driving again later starts afresh.
    loop.set({ linear: 0.1, angular: 0 });
    expect(sent[sent.length - 1].linear).toBe(0.1);
    loop.set({ linear: 0, angular: 0 });
    vi.useRealTimers();
  });
});
