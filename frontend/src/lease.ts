// Who drives, as this tab shows it: one operator holds the control lease, the others watch. The
// top bar names the driver and offers the one action that fits (take, request, release); the
// holder is asked when someone requests control; watchers get read-only teleop; anyone may engage
// the e-stop, only the driver releases it (releasing takes a free lease).
import type { Schemas } from "./api/client";

type Control = Schemas["ControlStatus"];
type You = Schemas["OperatorView"];

/** Where this tab stands. */
export type Role = "driver" | "watcher" | "free";

export interface LeaseAction {
  /** The client message it sends: acquire, request, release (a request is withdrawn by release). */
  message: "acquire" | "request" | "release";
  label: string;
  title: string;
}

export interface EstopButton {
  label: string;
  /** What a click does; null: nothing this tab may do (someone else must release it). */
  action: "engage" | "release" | null;
  title: string;
}

export interface LeaseView {
  role: Role;
  /** The top bar's "who drives". */
  driver: string;
  driverTitle: string;
  action: LeaseAction;
  /** The holder's prompt when someone requests control. */
  asked: { from: string; secondsLeft: number; text: string } | null;
  /** Whether teleop (keys, joystick, speed) is this tab's: the driver's, or anyone's while free. */
  canDrive: boolean;
  /** The watchers' note ("watching — Ada drives"); null when not watching. */
  watching: string | null;
  estop: EstopButton;
}

/** A lease that lapses within this many seconds says so. */
export const LAPSE_WARNING_S = 10;

const seconds = (s: number) => `${Math.max(0, Math.ceil(s))} s`;

/**
 * The view of the control lease for this tab: `control` and `you` from the state message;
 * `requesting` is whether this tab has a request waiting (see {@link RequestTracker}).
 */
export function leaseView(control: Control, you: You | null | undefined, requesting: boolean): LeaseView {
  const holder = control.lease_holder ?? null;
  const role: Role = you?.holds_lease ? "driver" : holder === null ? "free" : "watcher";
  const left =
    control.lease_idle_seconds == null ? null : control.lease_timeout_seconds - control.lease_idle_seconds;
  const lapse = left !== null && left < LAPSE_WARNING_S ? ` · lapses in ${seconds(left)}` : "";
  let driver: string;
  let driverTitle: string;
  let action: LeaseAction;
  if (role === "driver") {
    driver = `you drive${lapse}`;
    driverTitle = `You hold the control lease; it lapses after ${control.lease_timeout_seconds} s without your input`;
    action = { message: "release", label: "Release", title: "Give up control (a waiting request gets it)" };
  } else if (role === "free") {
    driver = "nobody drives";
    driverTitle = "The control lease is free: the first to drive (or take control) gets it";
    action = { message: "acquire", label: "Take control", title: "Hold the control lease" };
  } else {
    driver = `${holder} drives${lapse}`;
    driverTitle = `${holder} holds the control lease; you watch`;
    const request = control.request;
    action =
      requesting && request
        ? {
            message: "release",
            label: `Requested · ${seconds(request.seconds_left)}`,
            title: `Waiting for ${holder}'s answer; granted by itself in ${seconds(request.seconds_left)} unless denied. Click to withdraw.`,
          }
        : { message: "request", label: "Request control", title: `Ask ${holder} for control (granted after 10 s without an answer)` };
  }
  const request = control.request;
  const asked =
    role === "driver" && you?.asked && request
      ? {
          from: request.from,
          secondsLeft: request.seconds_left,
          text: `${request.from} asks for control (${seconds(request.seconds_left)})`,
        }
      : null;
  let estop: EstopButton;
  if (!control.estop) {
    estop = { label: "STOP", action: "engage", title: "Emergency stop (Space or Escape); anyone may engage it" };
  } else if (role === "driver") {
    estop = { label: "RELEASE", action: "release", title: "Release the emergency stop" };
  } else if (role === "free") {
    estop = {
      label: "Take control & release",
      action: "release",
      title: "Releasing the emergency stop takes the control lease",
    };
  } else {
    estop = {
      label: "STOPPED",
      action: null,
      title: `Only ${holder}, who drives, can release the emergency stop (request control to release it yourself)`,
    };
  }
  return {
    role,
    driver,
    driverTitle,
    action,
    asked,
    canDrive: role !== "watcher",
    watching: role === "watcher" ? `watching — ${holder} drives` : null,
    estop,
  };
}

/**
 * Whether this tab's request for control is still waiting. Names are not unique, so a waiting
 * request counts as this tab's only after this tab sent one; it ends when the lease comes
 * (granted), when the request, once seen, is gone without it (denied or withdrawn), when it never
 * shows (refused, or the lease was free and taken at once), or on a new connection.
 */
export class RequestTracker {
  private pending = false;
  private seen = false;
  private updates = 0;

  /** State messages without the request before it counts as never made (those in flight when it was sent). */
  constructor(private patience = 20) {}

  /** This tab sent a request. */
  sent() {
    this.pending = true;
    this.seen = false;
    this.updates = 0;
  }

  /** This tab withdrew it, or its connection ended. */
  clear() {
    this.pending = false;
  }

  get waiting(): boolean {
    return this.pending;
  }

  /** Follows a state message; says how a waiting request ended, if it did. */
  update(control: Control, you: You | null | undefined): "granted" | "denied" | null {
    if (!this.pending) return null;
    if (you?.holds_lease) {
      this.pending = false;
      return "granted";
    }
    const mine = control.request != null && control.request.from === you?.name;
    if (mine) {
      this.seen = true;
      return null;
    }
    if (this.seen) {
      this.pending = false;
      return control.lease_holder == null ? null : "denied";
    }
    if (++this.updates >= this.patience) this.pending = false;
    return null;
  }
}
