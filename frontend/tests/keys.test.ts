import { describe, expect, it } from "vitest";
import { drivesFrom, isEstopKey, isTextEntry } from "../src/keys";

const space = { code: "Space", key: " " };
const escape = { code: "Escape", key: "Escape" };
const slider = { tagName: "INPUT", type: "range" };
const button = { tagName: "BUTTON", type: "submit" };
const text = { tagName: "INPUT", type: "text" };

describe("the e-stop keys", () => {
  it("Space stops from anywhere but a text field: the slider, a button, a select, the page", () => {
    for (const target of [slider, button, { tagName: "SELECT" }, { tagName: "BODY" }, { tagName: "INPUT", type: "checkbox" }, null]) {
      expect(isEstopKey(space, target)).toBe(true);
    }
  });
  it("Space types in text fields (inputs, textarea, contenteditable); Escape stops there too", () => {
    for (const target of [text, { tagName: "input", type: "" }, { tagName: "INPUT", type: "search" }, { tagName: "TEXTAREA" }, { tagName: "DIV", isContentEditable: true }]) {
      expect(isTextEntry(target)).toBe(true);
      expect(isEstopKey(space, target)).toBe(false);
      expect(isEstopKey(escape, target)).toBe(true);
    }
  });
  it("Escape stops everywhere; other keys never", () => {
    for (const target of [slider, button, null]) expect(isEstopKey(escape, target)).toBe(true);
    expect(isEstopKey({ code: "KeyW", key: "w" }, button)).toBe(false);
    expect(isEstopKey({ code: "Enter", key: "Enter" }, button)).toBe(false);
    // A layout where the key is named but the code differs.
    expect(isEstopKey({ code: "", key: " " }, slider)).toBe(true);
  });
  it("number inputs and sliders are not text fields", () => {
    expect(isTextEntry({ tagName: "INPUT", type: "number" })).toBe(false);
    expect(isTextEntry(slider)).toBe(false);
    expect(isTextEntry(button)).toBe(false);
  });
});

describe("drive keys", () => {
  it("drive with the focus on the page, a button or the slider, not while typing or in fields the arrows edit", () => {
    expect(drivesFrom(null)).toBe(true);
    expect(drivesFrom({ tagName: "BODY" })).toBe(true);
    expect(drivesFrom(button)).toBe(true);
    expect(drivesFrom(slider)).toBe(true);
    expect(drivesFrom(text)).toBe(false);
    expect(drivesFrom({ tagName: "INPUT", type: "number" })).toBe(false);
    expect(drivesFrom({ tagName: "SELECT" })).toBe(false);
    expect(drivesFrom({ tagName: "TEXTAREA" })).toBe(false);
    expect(drivesFrom({ tagName: "DIV", isContentEditable: true })).toBe(false);
  });
});
