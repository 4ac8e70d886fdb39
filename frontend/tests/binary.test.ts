import { describe, expect, it } from "vitest";
import { parseBinary } from "../src/api/client";
import { ClockOffset, captureAge } from "../src/freshness";

const JPEG = [0xff, 0xd8, 0xff, 0xe0, 0, 0x10, 0x4a, 0x46, 0x49, 0x46];
const PNG = [0x89, 0x50, 0x4e, 0x47, 0x0d, 0x0a, 0x1a, 0x0a, 0, 0, 0, 0x0d];

function message(kind: number, sequence: number, capturedAt: number | null, file: number[]): ArrayBuffer {
  const header = capturedAt === null ? 9 : 17;
  const buffer = new ArrayBuffer(header + file.length);
  const view = new DataView(buffer);
  view.setUint8(0, kind);
  view.setBigUint64(1, BigInt(sequence), true);
  if (capturedAt !== null) view.setFloat64(9, capturedAt, true);
  new Uint8Array(buffer, header).set(file);
  return buffer;
}

describe("binary messages", () => {
  it("carry kind, sequence and capture time before the image", () => {
    for (const [kind, file] of [[1, JPEG], [2, PNG]] as const) {
      const f = parseBinary(message(kind, 42, 1_765_000_000.25, [...file]));
      expect(f?.kind).toBe(kind);
      expect(f?.sequence).toBe(42);
      expect(f?.capturedAt).toBe(1_765_000_000.25);
      expect([...(f?.payload ?? [])]).toEqual(file);
    }
  });
  it("still read a server's from before the capture time (no time: aged from arrival)", () => {
    const f = parseBinary(message(1, 7, null, JPEG));
    expect(f?.sequence).toBe(7);
    expect(f?.capturedAt).toBeUndefined();
    expect([...(f?.payload ?? [])]).toEqual(JPEG);
    expect(parseBinary(new ArrayBuffer(8))).toBeNull();
  });
});

describe("capture times", () => {
  it("estimate the server's clock from the heartbeat's time, the least delayed sample winning", () => {
    const clock = new ClockOffset(5);
    expect(clock.value).toBeNull();
    // The server's clock runs 100 s ahead; messages take 10 to 200 ms.
    clock.sample(1100.0, 1000.01);
    clock.sample(1100.5, 1000.7);
    expect(clock.value).toBeCloseTo(99.99, 6);
    for (let i = 0; i < 5; i++) clock.sample(1200 + i, 1100.2 + i);
    expect(clock.value).toBeCloseTo(99.8, 6);
  });
  it("age an image by when it was taken, on the server's clock", () => {
    expect(captureAge(1099.5, 1000, 100)).toBeCloseTo(0.5, 6);
    expect(captureAge(1100.2, 1000, 100)).toBe(0);
    expect(captureAge(undefined, 1000, 100)).toBe(0);
    expect(captureAge(1099.5, 1000, null)).toBe(0);
  });
});
