// How fresh what the page shows is: the connection (a heartbeat: the server sends a state message
// 10 times a second), the robot (its odometry's age) and the camera frame and costmap (their age).

/** The WebSocket itself. */
export type SocketState = "connecting" | "open" | "closed";
/** What the page tells the operator: `stale` is an open socket that went quiet. */
export type ConnectionState = SocketState | "stale";

/** No state message for this long (ms) on an open socket: stale. */
export const STALE_AFTER_MS = 1000;
/** Odometry older than this (seconds) is not live. */
export const ODOMETRY_FRESH_S = 1;
/** An image older than this (seconds) is marked stale. */
export const IMAGE_FRESH_S = 1;

/** The connection from the socket's state and when the last state message arrived (ms). */
export function connectionState(
  socket: SocketState,
  lastStateAt: number | null,
  now: number,
  staleAfterMs = STALE_AFTER_MS,
): ConnectionState {
  if (socket !== "open") return socket;
  if (lastStateAt === null) return "connecting";
  return now - lastStateAt > staleAfterMs ? "stale" : "open";
}

/** The connection pill: short text (the top bar must not reflow), and its explanation. */
export function connectionLabel(state: ConnectionState, lastStateAt: number | null, now: number): { text: string; title: string } {
  const since = lastStateAt === null ? null : ((now - lastStateAt) / 1000).toFixed(1);
  switch (state) {
    case "open":
      return { text: "connected", title: "State messages from the server arrive (10 a second)" };
    case "connecting":
      return { text: "connecting…", title: "Connecting to the server" };
    case "stale":
      return {
        text: since === null ? "stale" : `stale ${since} s`,
        title: `Connected, but no state message from the server${since === null ? "" : ` for ${since} s`}: what the page shows is old`,
      };
    case "closed":
      return { text: "disconnected", title: "The connection to the server is lost; reconnecting…" };
  }
}

export interface TopicAge {
  topic: string;
  age_seconds?: number | null;
}

/** The odometry topic among a robot's (`/odom`, `…/odom`, `…/odometry`). */
export function odometryTopic<T extends TopicAge>(topics: readonly T[]): T | undefined {
  return topics.find((t) => /(^|\/)odom(etry)?$/.test(t.topic));
}

export interface RobotView {
  id: string;
  connected: boolean;
  topics: readonly TopicAge[];
  odometry?: { velocity: number[] } | null;
}

export type RobotLiveness = "live" | "silent" | "unknown";

export interface RobotStatus {
  state: RobotLiveness;
  /** Short: the top bar must not reflow. */
  label: string;
  title: string;
  /** The odometry's age now (seconds), when known. */
  odometryAge: number | null;
}

/**
 * The robot's state from the last state message, received at `receivedAt` (ms), seen at `now`:
 * live only while the connection is fresh and its odometry is under a second old (its age in the
 * message plus the time since the message came).
 */
export function robotStatus(
  robot: RobotView | null | undefined,
  connection: ConnectionState,
  receivedAt: number | null,
  now: number,
): RobotStatus {
  if (!robot) return { state: "unknown", label: "robot: –", title: "No state from the server yet", odometryAge: null };
  const since = receivedAt === null ? 0 : Math.max(0, (now - receivedAt) / 1000);
  const topic = odometryTopic(robot.topics);
  let age: number | null;
  if (topic) age = topic.age_seconds == null ? null : topic.age_seconds + since;
  // No odometry topic listed: the link's own verdict on its topics stands in for the age.
  else age = robot.odometry && robot.connected ? since : null;
  const name = `robot: ${robot.id}`;
  if (connection !== "open") {
    const why = connection === "stale" ? "no fresh state from the server" : connection === "closed" ? "disconnected from the server" : "connecting";
    return { state: "unknown", label: `${name} · no data`, title: `Unknown: ${why}`, odometryAge: age };
  }
  if (age === null) return { state: "silent", label: `${name} · no odometry`, title: "No odometry has arrived from the robot", odometryAge: null };
  const old = `odometry ${age.toFixed(1)} s old`;
  if (age >= ODOMETRY_FRESH_S) return { state: "silent", label: `${name} · silent ${age.toFixed(1)} s`, title: `Silent: ${old}`, odometryAge: age };
  return { state: "live", label: `${name} · live`, title: `Live: ${old}`, odometryAge: age };
}

/** Seconds since an image arrived at `receivedAt` (ms), plus how old it already was then. */
export function imageAge(receivedAt: number | null, now: number, ageAtArrival = 0): number | null {
  if (receivedAt === null) return null;
  return Math.max(0, (now - receivedAt) / 1000) + Math.max(0, ageAtArrival);
}

/** The badge on an image: "0.3 s", "stale 6.2 s", or "none" before the first. */
export function ageBadge(age: number | null, freshS = IMAGE_FRESH_S): { text: string; stale: boolean } {
  if (age === null) return { text: "none yet", stale: true };
  const text = age < 60 ? `${age.toFixed(1)} s` : `${Math.floor(age / 60)} min`;
  return age < freshS ? { text, stale: false } : { text: `stale ${text}`, stale: true };
}

/** A velocity `[linear, angular]` or `{linear, angular}` as the page shows it. */
export function formatVelocity(v: { linear: number; angular: number } | readonly number[] | null | undefined): string {
  if (!v) return "– m/s · – rad/s";
  const [linear, angular] = "linear" in v ? [v.linear, v.angular] : [v[0], v[1]];
  const fixed = (x: number) => (Math.abs(x) < 0.005 ? 0 : x).toFixed(2);
  return `${fixed(linear)} m/s · ${fixed(angular)} rad/s`;
}

/** The measured speed, or why there is none (odometry missing or stale). */
export function measuredSpeed(velocity: readonly number[] | null | undefined, status: RobotStatus): string {
  if (!velocity || status.odometryAge === null) return "– (no odometry)";
  if (status.state !== "live") return `${formatVelocity(velocity)} (stale)`;
  return formatVelocity(velocity);
}

/**
 * The server's clock relative to this page's (seconds to add to `Date.now() / 1000`), from the
 * `server_time` of state messages: each sample is the offset less the message's transit time, so
 * the largest of the recent ones is the best estimate (a burst of late messages after a freeze
 * does not pull it down).
 */
export class ClockOffset {
  private samples: number[] = [];
  constructor(private keep = 50) {}

  /** A state message made at `serverTime` arrived at `localTime` (both Unix seconds). */
  sample(serverTime: number, localTime: number) {
    if (!Number.isFinite(serverTime)) return;
    this.samples.push(serverTime - localTime);
    if (this.samples.length > this.keep) this.samples.shift();
  }

  /** `null` until a state message carried the server's time. */
  get value(): number | null {
    return this.samples.length ? Math.max(...this.samples) : null;
  }
}

/**
 * How old an image was when it arrived at `arrivedAt` (Unix seconds, this page's clock), from its
 * capture time (Unix seconds, the server's clock) and the clocks' offset; 0 when either is unknown.
 */
export function captureAge(capturedAt: number | undefined, arrivedAt: number, offset: number | null): number {
  if (capturedAt === undefined || offset === null || !Number.isFinite(capturedAt)) return 0;
  return Math.max(0, arrivedAt + offset - capturedAt);
}
