import { describe, expect, it } from "vitest";
import { NoticeBoard, noticeText } from "../src/notices";

describe("notices", () => {
  it("a flood of the same refusal is one notice with a repeat count", () => {
    const board = new NoticeBoard();
    // 55 refused teleop messages in 3 s (one every 55 ms).
    for (let i = 0; i < 55; i++) board.push("the emergency stop is engaged; release it first", "error", i * 55);
    expect(board.visible.length).toBe(1);
    expect(board.visible[0].count).toBe(55);
    expect(noticeText(board.visible[0])).toBe("the emergency stop is engaged; release it first (×55)");
    // It stays while it repeats, and goes a while after the last.
    expect(board.expire(54 * 55 + 7000)).toEqual([]);
    expect(board.expire(54 * 55 + 8000).length).toBe(1);
    expect(board.visible.length).toBe(0);
  });
  it("the same text after the repeat window is a fresh notice; another level is another notice", () => {
    const board = new NoticeBoard({ repeatWindowMs: 1000, maxVisible: 3, lifeMs: () => 10_000 });
    const a = board.push("x", "info", 0);
    expect(board.push("x", "info", 900).repeat).toBe(true);
    const later = board.push("x", "info", 2500);
    expect(later.repeat).toBe(false);
    expect(later.notice.id).not.toBe(a.notice.id);
    expect(later.notice.count).toBe(1);
    expect(board.visible.length).toBe(1);
    board.push("x", "error", 2600);
    expect(board.visible.length).toBe(2);
  });
  it("at most a few at once: a new one pushes out the oldest, errors last", () => {
    const board = new NoticeBoard();
    board.push("e1", "error", 0);
    board.push("i1", "info", 1);
    board.push("i2", "info", 2);
    const pushed = board.push("i3", "info", 3);
    expect(pushed.evicted.map((n) => n.text)).toEqual(["i1"]);
    expect(board.visible.map((n) => n.text)).toEqual(["e1", "i2", "i3"]);
    for (let i = 0; i < 40; i++) board.push(`distinct ${i}`, "info", 10 + i);
    expect(board.visible.length).toBe(3);
    expect(board.visible[0].text).toBe("e1");
    expect(board.dropped).toBe(41);
    // All errors: the oldest goes.
    const errors = new NoticeBoard();
    for (const t of ["a", "b", "c", "d"]) errors.push(t, "error", 0);
    expect(errors.visible.map((n) => n.text)).toEqual(["b", "c", "d"]);
  });
  it("expires by level and can be dismissed", () => {
    const board = new NoticeBoard();
    board.push("saved", "info", 0);
    const e = board.push("failed", "error", 0);
    expect(board.nextExpiry).toBe(4000);
    expect(board.expire(4000).map((n) => n.text)).toEqual(["saved"]);
    board.dismiss(e.notice.id);
    expect(board.visible.length).toBe(0);
    expect(board.nextExpiry).toBeUndefined();
  });
});
