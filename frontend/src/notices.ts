// The notices in the corner: de-duplicated (the same text again within a few seconds is one notice
// with a repeat count) and rate-limited (a few at once; a new one pushes out the oldest, errors
// last). Pure bookkeeping over a clock the caller passes in; app.ts draws the result.

export interface Notice {
  id: number;
  text: string;
  level: string;
  /** How many times it was raised (1 = once). */
  count: number;
  /** When it was last raised (ms). */
  last: number;
  /** When it goes away (ms). */
  expires: number;
}

export interface NoticeOptions {
  /** The same text and level again within this long of its last time is a repeat (ms). */
  repeatWindowMs: number;
  /** At most this many notices at once. */
  maxVisible: number;
  /** How long a notice stays after it was last raised (ms), by level. */
  lifeMs: (level: string) => number;
}

export const DEFAULT_NOTICES: NoticeOptions = {
  repeatWindowMs: 5000,
  maxVisible: 3,
  lifeMs: (level) => (level === "error" ? 8000 : 4000),
};

export type PushResult = { notice: Notice; repeat: boolean; evicted: Notice[] };

export class NoticeBoard {
  private notices: Notice[] = [];
  private nextId = 1;
  /** Notices pushed out before they expired (a flood of different ones). */
  dropped = 0;

  constructor(private options: NoticeOptions = DEFAULT_NOTICES) {}

  /** Raises a notice at `now` (ms). */
  push(text: string, level: string, now: number): PushResult {
    this.expire(now);
    const same = this.notices.find((n) => n.text === text && n.level === level);
    if (same && now - same.last <= this.options.repeatWindowMs) {
      same.count += 1;
      same.last = now;
      same.expires = now + this.options.lifeMs(level);
      return { notice: same, repeat: true, evicted: [] };
    }
    const notice: Notice = { id: this.nextId++, text, level, count: 1, last: now, expires: now + this.options.lifeMs(level) };
    const evicted: Notice[] = [];
    if (same) {
      // Outside the repeat window: the old one makes way for the new one.
      this.notices = this.notices.filter((n) => n !== same);
      evicted.push(same);
    }
    while (this.notices.length >= this.options.maxVisible) {
      // Errors stay longest: push out the oldest other notice first.
      const victim = this.notices.find((n) => n.level !== "error") ?? this.notices[0];
      this.notices = this.notices.filter((n) => n !== victim);
      evicted.push(victim);
      this.dropped += 1;
    }
    this.notices.push(notice);
    return { notice, repeat: false, evicted };
  }

  /** Removes the notices expired at `now`; returns them. */
  expire(now: number): Notice[] {
    const gone = this.notices.filter((n) => n.expires <= now);
    if (gone.length) this.notices = this.notices.filter((n) => n.expires > now);
    return gone;
  }

  dismiss(id: number) {
    this.notices = this.notices.filter((n) => n.id !== id);
  }

  /** The notices to show, oldest first. */
  get visible(): readonly Notice[] {
    return this.notices;
  }

  /** When the next notice expires (ms), if any. */
  get nextExpiry(): number | undefined {
    return this.notices.length ? Math.min(...this.notices.map((n) => n.expires)) : undefined;
  }
}

/** A notice's text with its repeat count. */
export function noticeText(n: Pick<Notice, "text" | "count">): string {
  return n.count > 1 ? `${n.text} (×${n.count})` : n.text;
}
