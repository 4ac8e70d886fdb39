import { describe, expect, it } from "vitest";
import type { Schemas } from "../src/api/client";
import { diskText, formatBytes, publisherConflict, recordingBlocked, robotWarnings } from "../src/status";

type Robot = Schemas["RobotInfo"];

function robot(over: Partial<Robot> = {}): Robot {
  return {
    id: "sim",
    kind: "simulated",
    connected: true,
    topics: [{ topic: "/odom", messages: 10, rejected: 0, publishers: 1 }],
    warnings: [],
    ...over,
  } as Robot;
}
const storage = (over: Partial<Schemas["StorageStatus"]> = {}) => ({ free_bytes: 50 * 2 ** 30, min_free_bytes: 200 * 2 ** 20, problem: null, ...over });
const TWO = "more than one robot publishes on /odom (2 publishers): their frames and odometry would mix";

describe("free disk space", () => {
  it("in binary units", () => {
    expect(formatBytes(512)).toBe("512 B");
    expect(formatBytes(1536)).toBe("1.5 KiB");
    expect(formatBytes(200 * 2 ** 20)).toBe("200 MiB");
    expect(formatBytes(118.4 * 2 ** 30)).toBe("118 GiB");
    expect(formatBytes(3.44 * 2 ** 40)).toBe("3.4 TiB");
    expect(formatBytes(Number.NaN)).toBe("–");
  });
  it("with the margin recordings need", () => {
    expect(diskText(storage())).toBe("disk: 50.0 GiB free (recordings need 200 MiB)");
    expect(diskText(storage({ free_bytes: null }))).toBe("disk: free space unknown (recordings need 200 MiB)");
    expect(diskText(null)).toBe("disk: –");
  });
});

describe("the robot's warnings", () => {
  it("are listed as the server says them", () => {
    expect(robotWarnings(robot())).toEqual([]);
    expect(robotWarnings(robot({ warnings: [TWO, "/camera/image_raw/compressed: 5000x5000 image refused"] }))).toHaveLength(2);
  });
  it("two publishers on a topic: by the topic count or by the warning", () => {
    expect(publisherConflict(robot())).toBe(false);
    expect(publisherConflict(robot({ topics: [{ topic: "/odom", messages: 1, rejected: 0, publishers: 2, required: true }] }))).toBe(true);
    expect(publisherConflict(robot({ warnings: [TWO] }))).toBe(true);
    expect(publisherConflict(robot({ warnings: ["/odom: odometry with NaN refused"] }))).toBe(false);
  });
});

describe("starting a recording", () => {
  it("is allowed with one publisher per topic and room on the disk", () => {
    expect(recordingBlocked({ robot: robot(), storage: storage() })).toBeNull();
    // Other warnings do not stop it.
    expect(recordingBlocked({ robot: robot({ warnings: ["/odom: odometry with NaN refused"] }), storage: storage() })).toBeNull();
  });
  it("is off while two robots publish, saying so", () => {
    expect(recordingBlocked({ robot: robot({ warnings: [TWO] }), storage: storage() })).toBe(`Recording is off: ${TWO}`);
  });
  it("is off while the disk refuses writing, with the server's reason", () => {
    const problem = "the disk of /data has 12 MiB free, below the margin for recording";
    expect(recordingBlocked({ robot: robot(), storage: storage({ problem }) })).toBe(`Recording is off: ${problem}`);
    expect(recordingBlocked({ robot: robot({ warnings: [TWO] }), storage: storage({ problem }) })).toBe(`Recording is off: ${TWO}; ${problem}`);
  });
});
