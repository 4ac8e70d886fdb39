import { describe, expect, it } from "vitest";
import { ageBadge, connectionLabel, connectionState, formatVelocity, imageAge, measuredSpeed, odometryTopic, robotStatus } from "../src/freshness";

const robot = (odomAge: number | null, connected = true) => ({
  id: "sim",
  connected,
  topics: [
    { topic: "/camera/image_raw", age_seconds: 0.05 },
    { topic: "/odom", age_seconds: odomAge },
  ],
  odometry: { velocity: [0.31, -0.004] },
});

describe("the connection", () => {
  it("is open only while state messages keep coming (10 a second): stale after 1 s without one", () => {
    expect(connectionState("open", 1000, 1500)).toBe("open");
    expect(connectionState("open", 1000, 2000)).toBe("open");
    expect(connectionState("open", 1000, 2001)).toBe("stale");
    // A server frozen for 5 s.
    expect(connectionState("open", 1000, 6000)).toBe("stale");
    expect(connectionLabel("stale", 1000, 6000).text).toBe("stale 5.0 s");
    expect(connectionLabel("stale", 1000, 6000).title).toMatch(/no state message from the server for 5.0 s/);
  });
  it("is connecting until the first state message, and disconnected when the socket closes", () => {
    expect(connectionState("open", null, 5000)).toBe("connecting");
    expect(connectionState("connecting", 1000, 1100)).toBe("connecting");
    expect(connectionState("closed", 1000, 1100)).toBe("closed");
    expect(connectionLabel("closed", 1000, 1100).text).toBe("disconnected");
    expect(connectionLabel("open", 1000, 1100).text).toBe("connected");
  });
});

describe("the robot", () => {
  it("finds its odometry topic under any namespace", () => {
    expect(odometryTopic([{ topic: "/robot1/odom" }])?.topic).toBe("/robot1/odom");
    expect(odometryTopic([{ topic: "odometry" }])?.topic).toBe("odometry");
    expect(odometryTopic([{ topic: "/odom_raw" }, { topic: "/camera" }])).toBeUndefined();
  });
  it("is live only while its odometry is under 1 s old, counting the time since the message", () => {
    expect(robotStatus(robot(0.05), "open", 1000, 1100)).toMatchObject({ state: "live", label: "robot: sim · live" });
    expect(robotStatus(robot(0.05), "open", 1000, 1100).odometryAge).toBeCloseTo(0.15, 6);
    const silent = robotStatus(robot(2.5), "open", 1000, 1000);
    expect(silent.state).toBe("silent");
    expect(silent.label).toBe("robot: sim · silent 2.5 s");
    expect(silent.title).toBe("Silent: odometry 2.5 s old");
    // Fresh in the message, but the message is 0.96 s old by now.
    expect(robotStatus(robot(0.05), "open", 1000, 1960).state).toBe("silent");
    expect(robotStatus(robot(null), "open", 1000, 1000).label).toBe("robot: sim · no odometry");
  });
  it("is never live while the connection is stale or closed", () => {
    for (const c of ["stale", "closed", "connecting"] as const) {
      const s = robotStatus(robot(0.01), c, 1000, 1000);
      expect(s.state).toBe("unknown");
      expect(s.label).toBe("robot: sim · no data");
    }
    expect(robotStatus(null, "open", null, 0).state).toBe("unknown");
  });
  it("falls back to the link's verdict when no odometry topic is listed", () => {
    const noTopics = { id: "r", connected: true, topics: [], odometry: { velocity: [0, 0] } };
    expect(robotStatus(noTopics, "open", 1000, 1200).state).toBe("live");
    expect(robotStatus({ ...noTopics, connected: false }, "open", 1000, 1200).state).toBe("silent");
  });
});

describe("image ages and speeds", () => {
  it("counts an image's age from its arrival (plus its age then, if known)", () => {
    expect(imageAge(null, 5000)).toBeNull();
    expect(imageAge(1000, 1300)).toBeCloseTo(0.3, 6);
    expect(imageAge(1000, 1300, 0.2)).toBeCloseTo(0.5, 6);
  });
  it("badges fresh and stale images", () => {
    expect(ageBadge(0.3)).toEqual({ text: "0.3 s", stale: false });
    expect(ageBadge(6.2)).toEqual({ text: "stale 6.2 s", stale: true });
    expect(ageBadge(125)).toEqual({ text: "stale 2 min", stale: true });
    expect(ageBadge(null).stale).toBe(true);
  });
  it("shows the measured speed beside the commanded one, marked when the odometry is old", () => {
    expect(formatVelocity({ linear: 0.25, angular: -0 })).toBe("0.25 m/s · 0.00 rad/s");
    expect(formatVelocity([0.31, -0.004])).toBe("0.31 m/s · 0.00 rad/s");
    const live = robotStatus(robot(0.05), "open", 1000, 1000);
    expect(measuredSpeed([0.31, 0.2], live)).toBe("0.31 m/s · 0.20 rad/s");
    const old = robotStatus(robot(3), "open", 1000, 1000);
    expect(measuredSpeed([0.31, 0.2], old)).toBe("0.31 m/s · 0.20 rad/s (stale)");
    expect(measuredSpeed(undefined, robotStatus(robot(null), "open", 1000, 1000))).toBe("– (no odometry)");
  });
});
