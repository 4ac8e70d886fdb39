// What is wrong with the robot's data or the disk, as the dashboard says it: the red warning
// banner (robot.warnings), free disk space, and why "Start recording" is off.
import type { Schemas } from "./api/client";

type Robot = Schemas["RobotInfo"];
type Storage = Schemas["StorageStatus"];

const UNITS = ["B", "KiB", "MiB", "GiB", "TiB", "PiB"];

/** Bytes in binary units: "512 B", "3.4 MiB", "118 GiB". */
export function formatBytes(bytes: number): string {
  if (!Number.isFinite(bytes) || bytes < 0) return "–";
  let value = bytes;
  let unit = 0;
  while (value >= 1024 && unit < UNITS.length - 1) {
    value /= 1024;
    unit++;
  }
  const digits = unit === 0 || value >= 100 ? 0 : 1;
  return `${value.toFixed(digits)} ${UNITS[unit]}`;
}

/** The disk line near the recording controls. */
export function diskText(storage: Storage | null | undefined): string {
  if (!storage) return "disk: –";
  const free = storage.free_bytes == null ? "free space unknown" : `${formatBytes(storage.free_bytes)} free`;
  return `disk: ${free} (recordings need ${formatBytes(storage.min_free_bytes)})`;
}

/** The robot's warnings for the banner (none: no banner). */
export function robotWarnings(robot: Robot | null | undefined): string[] {
  return (robot?.warnings ?? []).filter((w) => w.trim() !== "");
}

/** Whether more than one publisher sends on a robot topic (two robots' data would mix). */
export function publisherConflict(robot: Robot | null | undefined): boolean {
  if (!robot) return false;
  return robot.topics.some((t) => t.publishers > 1) || robot.warnings.some((w) => /publish/i.test(w));
}

/**
 * Why a recording cannot start now (the server would refuse it), or null: a second publisher on a
 * robot topic, or the disk (below the margin, full, the data folder gone).
 */
export function recordingBlocked(state: Pick<Schemas["LiveState"], "robot" | "storage"> | null | undefined): string | null {
  if (!state) return null;
  const reasons: string[] = [];
  if (publisherConflict(state.robot)) {
    const warning = state.robot.warnings.find((w) => /publish/i.test(w));
    reasons.push(warning ?? "more than one robot publishes on a robot topic: their data would mix");
  }
  if (state.storage?.problem) reasons.push(state.storage.problem);
  return reasons.length ? `Recording is off: ${reasons.join("; ")}` : null;
}
