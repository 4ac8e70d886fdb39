// Which keys do what, wherever the focus is: Space and Escape engage the e-stop from anywhere on
// the page; inside a text field Space types and only Escape stops.

/** What a key event's target is, as far as the keyboard is concerned (an element, or its parts). */
export interface KeyTarget {
  tagName?: string;
  /** `type` of an input. */
  type?: string;
  isContentEditable?: boolean;
}

/** Input types that take typed text (a space is a character there). */
const TEXT_INPUTS = new Set(["", "text", "search", "email", "url", "tel", "password"]);

/** Whether the target takes typed text: a text input, a textarea or contenteditable. */
export function isTextEntry(target: KeyTarget | null | undefined): boolean {
  if (!target) return false;
  if (target.isContentEditable) return true;
  const tag = (target.tagName ?? "").toUpperCase();
  if (tag === "TEXTAREA") return true;
  return tag === "INPUT" && TEXT_INPUTS.has((target.type ?? "").toLowerCase());
}

/** The key of an event, as much as the rules need. */
export interface KeyPress {
  code: string;
  key: string;
}

const isSpace = (e: KeyPress) => e.code === "Space" || e.key === " ";
const isEscape = (e: KeyPress) => e.code === "Escape" || e.key === "Escape" || e.key === "Esc";

/**
 * Whether this key engages the e-stop with the focus on `target`: Escape always, Space unless the
 * target takes typed text. The caller prevents the key's default action (keydown and keyup), so a
 * focused button is not clicked and a page is not scrolled by it.
 */
export function isEstopKey(e: KeyPress, target: KeyTarget | null | undefined): boolean {
  if (isEscape(e)) return true;
  return isSpace(e) && !isTextEntry(target);
}

/**
 * Whether drive keys (W A S D, arrows) drive with the focus on `target`: not while typing, nor in
 * fields the arrows edit (number inputs, selects); a slider or a button does not keep the robot
 * from being driven.
 */
export function drivesFrom(target: KeyTarget | null | undefined): boolean {
  if (!target) return true;
  if (isTextEntry(target)) return false;
  const tag = (target.tagName ?? "").toUpperCase();
  if (tag === "SELECT") return false;
  return !(tag === "INPUT" && (target.type ?? "").toLowerCase() !== "range");
}
