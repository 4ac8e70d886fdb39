import { describe, expect, it } from "vitest";
import { EMPTY_NAVIGATE, EMPTY_RECORDINGS, GUIDE_STEPS, emptyGoals, emptyMaps, guideDismissed, nextStep, setGuideDismissed } from "../src/guide";

function memory(): Storage {
  const m = new Map<string, string>();
  return {
    getItem: (k) => m.get(k) ?? null,
    setItem: (k, v) => void m.set(k, v),
    removeItem: (k) => void m.delete(k),
    clear: () => m.clear(),
    key: () => null,
    get length() {
      return m.size;
    },
  };
}

describe("the guide", () => {
  it("has the four steps in the order of work", () => {
    expect(GUIDE_STEPS.map((s) => s.view)).toEqual(["drive", "maps", "maps", "navigate"]);
    expect(GUIDE_STEPS.map((s) => s.title)).toEqual(["Teach", "Build a map", "Pick a goal", "Navigate"]);
  });
  it("points at the first step not done", () => {
    expect(nextStep({})).toBe(0);
    expect(nextStep({ recordings: 0, maps: 0 })).toBe(0);
    expect(nextStep({ recordings: 1, maps: 0 })).toBe(1);
    expect(nextStep({ recordings: 1, maps: 1 })).toBe(2);
    expect(nextStep({ recordings: 0, maps: 2, goals: 0 })).toBe(2);
    expect(nextStep({ recordings: 1, maps: 1, goals: 1 })).toBe(3);
  });
  it("shows on a first visit and stays dismissed", () => {
    const storage = memory();
    expect(guideDismissed(storage)).toBe(false);
    setGuideDismissed(storage, true);
    expect(guideDismissed(storage)).toBe(true);
    setGuideDismissed(storage, false);
    expect(guideDismissed(storage)).toBe(false);
    expect(guideDismissed(undefined)).toBe(false);
    const broken = { getItem: () => { throw new Error("denied"); } };
    expect(guideDismissed(broken)).toBe(false);
  });
});

describe("empty states", () => {
  it("lead to the step before", () => {
    expect(EMPTY_RECORDINGS.text).toMatch(/record a teach run first/);
    expect(EMPTY_RECORDINGS.link?.view).toBe("drive");
    expect(emptyMaps(0).link?.view).toBe("drive");
    expect(emptyMaps(2).text).toMatch(/Build map/);
    expect(emptyMaps(2).link).toBeUndefined();
    expect(emptyGoals(true).text).toMatch(/click the goal object/);
    expect(emptyGoals(false).text).toMatch(/Open a map/);
    expect(EMPTY_NAVIGATE.text).toMatch(/pick a goal/);
    expect(EMPTY_NAVIGATE.link?.view).toBe("maps");
  });
});
