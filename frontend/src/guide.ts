// The order of work a newcomer is led through (teach → build map → pick goal → navigate): the
// first-visit guide, remembered as dismissed in localStorage, and the empty states of the views.

export interface GuideStep {
  /** The view it happens in. */
  view: "drive" | "maps" | "navigate";
  title: string;
  text: string;
}

export const GUIDE_STEPS: readonly GuideStep[] = [
  { view: "drive", title: "Teach", text: "Drive the robot along the route with “Start recording” on (W A S D or the joystick)." },
  { view: "maps", title: "Build a map", text: "In Maps, press “Build map” on the recording and wait for its job." },
  { view: "maps", title: "Pick a goal", text: "Open the map and click the goal object in one of its frames." },
  { view: "navigate", title: "Navigate", text: "Choose the goal in Navigate and press Start (or “Navigate” beside the goal)." },
];

/** What the operator has made so far; `undefined` = not known yet. */
export interface Progress {
  recordings?: number;
  maps?: number;
  goals?: number;
}

/** The index of the first step not done yet (GUIDE_STEPS.length when all are). */
export function nextStep(p: Progress): number {
  if (!p.recordings && !p.maps) return 0;
  if (!p.maps) return 1;
  if (!p.goals) return 2;
  return 3;
}

const DISMISSED = "mnav-guide-dismissed";

export function guideDismissed(storage: Pick<Storage, "getItem"> | undefined): boolean {
  try {
    return storage?.getItem(DISMISSED) === "1";
  } catch {
    return false;
  }
}

export function setGuideDismissed(storage: Pick<Storage, "setItem" | "removeItem"> | undefined, dismissed: boolean) {
  try {
    if (dismissed) storage?.setItem(DISMISSED, "1");
    else storage?.removeItem(DISMISSED);
  } catch {
    // Private mode without storage: the guide comes back next visit.
  }
}

/** An empty list's message: text, and the view a link in it leads to. */
export interface EmptyState {
  text: string;
  link?: { view: string; label: string };
}

export const EMPTY_RECORDINGS: EmptyState = {
  text: "No recordings yet. Drive the robot and record a teach run first:",
  link: { view: "drive", label: "Drive view" },
};

export function emptyMaps(recordings: number): EmptyState {
  return recordings
    ? { text: "No maps yet: press “Build map” on a recording above." }
    : { text: "No maps yet: a map is built from a teach recording, so record one first:", link: { view: "drive", label: "Drive view" } };
}

export const EMPTY_JOBS: EmptyState = { text: "No map builds running." };

export function emptyGoals(mapOpen: boolean): EmptyState {
  return mapOpen
    ? { text: "No goals in this map yet: click the goal object in a frame above." }
    : { text: "Open a map (Maps list, “Open”) to pick a goal in one of its frames." };
}

export const EMPTY_NAVIGATE: EmptyState = {
  text: "No goal yet: open a map in Maps (its goals are listed here then) and pick a goal by clicking the goal object in a map frame:",
  link: { view: "maps", label: "Maps view" },
};
