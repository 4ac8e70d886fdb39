// Teleop input → velocity commands: keyboard (hold-to-drive) and an on-screen joystick.

export interface Velocity {
  linear: number;
  angular: number;
}

export interface Limits {
  /** m/s */
  maxLinear: number;
  /** rad/s */
  maxAngular: number;
}

const FORWARD = ["w", "arrowup"];
const BACK = ["s", "arrowdown"];
const LEFT = ["a", "arrowleft"];
const RIGHT = ["d", "arrowright"];

/** Keys that drive (lower case `KeyboardEvent.key`). */
export function isDriveKey(key: string): boolean {
  const k = key.toLowerCase();
  return [...FORWARD, ...BACK, ...LEFT, ...RIGHT].includes(k);
}

/**
 * The command for the keys held: forward/back and left/right (positive angular turns left, REP 103),
 * scaled by `speed` (0..1), or full speed while `fast` (Shift) is held.
 */
export function velocityFromKeys(held: ReadonlySet<string>, speed: number, fast: boolean, limits: Limits): Velocity {
  const any = (keys: string[]) => keys.some((k) => held.has(k));
  const forward = (any(FORWARD) ? 1 : 0) - (any(BACK) ? 1 : 0);
  const turn = (any(LEFT) ? 1 : 0) - (any(RIGHT) ? 1 : 0);
  const scale = fast ? 1 : clamp(speed, 0, 1);
  // Turning while backing up keeps the same sense as steering a car in reverse.
  const angular = turn * scale * limits.maxAngular * (forward < 0 ? -1 : 1);
  return { linear: forward * scale * limits.maxLinear, angular: angular + 0 };
}

/**
 * The command for a joystick deflection `(dx, dy)` in −1..1 (right, down positive, as on screen):
 * up drives forward, left turns left; a small dead zone around the centre; the magnitude is capped at 1.
 */
export function velocityFromJoystick(dx: number, dy: number, speed: number, limits: Limits): Velocity {
  const r = Math.hypot(dx, dy);
  if (r < 0.08) return { linear: 0, angular: 0 };
  const s = r > 1 ? 1 / r : 1;
  const scale = clamp(speed, 0, 1);
  return {
    linear: -dy * s * scale * limits.maxLinear + 0,
    angular: -dx * s * scale * limits.maxAngular + 0,
  };
}

export function clamp(v: number, lo: number, hi: number): number {
  return Math.min(hi, Math.max(lo, v));
}

/**
 * Sends the current command at a fixed rate while an input is active, and a single zero when it ends
 * (the server's watchdog stops the robot anyway 150 ms after the last command).
 */
export class TeleopLoop {
  private timer?: ReturnType<typeof setInterval>;
  private command: Velocity = { linear: 0, angular: 0 };

  constructor(
    private send: (v: Velocity) => void,
    private periodMs = 50,
  ) {}

  set(v: Velocity) {
    const active = v.linear !== 0 || v.angular !== 0;
    this.command = v;
    if (active && this.timer === undefined) {
      this.send(v);
      this.timer = setInterval(() => this.send(this.command), this.periodMs);
    } else if (!active && this.timer !== undefined) {
      clearInterval(this.timer);
      this.timer = undefined;
      this.send({ linear: 0, angular: 0 });
    }
  }

  /** Stops sending without a last zero (this page no longer drives: its commands would be refused). */
  cancel() {
    clearInterval(this.timer);
    this.timer = undefined;
    this.command = { linear: 0, angular: 0 };
  }

  get active(): boolean {
    return this.timer !== undefined;
  }
}
