// What every view shares: the API, the live connection, the newest state and images.
import { Api, BINARY_CAMERA, BINARY_COSTMAP, Live } from "./api/client";
import type { BinaryFrame, Hello, LiveState, Schemas, ServerMessage } from "./api/client";
import { askName, askToken } from "./dialogs";
import { ClockOffset, ageBadge, captureAge, connectionState, imageAge, robotStatus } from "./freshness";
import type { ConnectionState, RobotStatus, SocketState } from "./freshness";
import type { EmptyState, Progress } from "./guide";
import { RequestTracker, leaseView } from "./lease";
import type { LeaseView } from "./lease";
import { NoticeBoard, noticeText } from "./notices";
import { liveUrl, storeName, storeToken, storedName, storedToken, tokenFromAddress } from "./operator";

type Listener<T> = (value: T) => void;

/** A value that views subscribe to. */
export class Signal<T> {
  private listeners = new Set<Listener<T>>();
  constructor(public value: T) {}
  set(value: T) {
    this.value = value;
    for (const l of this.listeners) l(value);
  }
  subscribe(l: Listener<T>): () => void {
    this.listeners.add(l);
    return () => this.listeners.delete(l);
  }
}

/** A decoded image, newest only: a frame still decoding when the next arrives is dropped. */
export class LatestImage {
  bitmap: ImageBitmap | null = null;
  sequence = -1;
  /** When the shown image's message arrived (`performance.now()` ms); null before the first. */
  receivedAt: number | null = null;
  /** How old the shown image already was when it arrived (seconds; 0 unless the message says). */
  ageAtArrival = 0;
  private decoding = false;
  private pending: { frame: BinaryFrame; at: number; ageAtArrival: number } | null = null;
  readonly updates = new Signal<number>(-1);

  constructor(private type: string) {}

  /** A frame that arrived at `at` (`performance.now()` ms), `ageAtArrival` seconds old then. */
  push(frame: BinaryFrame, at = performance.now(), ageAtArrival = 0) {
    if (frame.sequence <= this.sequence) return;
    this.pending = { frame, at, ageAtArrival };
    if (!this.decoding) void this.decode();
  }

  private async decode() {
    this.decoding = true;
    while (this.pending) {
      const { frame, at, ageAtArrival } = this.pending;
      this.pending = null;
      try {
        const bitmap = await createImageBitmap(new Blob([frame.payload as BlobPart], { type: this.type }));
        this.bitmap?.close();
        this.bitmap = bitmap;
        this.sequence = frame.sequence;
        this.receivedAt = at;
        this.ageAtArrival = ageAtArrival;
        this.updates.set(frame.sequence);
      } catch {
        // A broken image: skip it, the next one replaces it.
      }
    }
    this.decoding = false;
  }
}

/** How long a control call waits for the connection's hello (its operator id) before going anonymous. */
const HELLO_WAIT_MS = 3000;

/** The server's token for this tab: a `?token=` in the address (then taken out of it), or sessionStorage. */
function initialToken(): string | undefined {
  const session = globalThis.sessionStorage;
  const fromAddress = tokenFromAddress(location.search);
  if (fromAddress.token) {
    storeToken(session, fromAddress.token);
    history.replaceState(history.state, "", `${location.pathname}${fromAddress.search}${location.hash}`);
  }
  return storedToken(session) ?? undefined;
}

export class App {
  /** The operator's name (localStorage), sent as `name=`; null until asked. */
  readonly name = new Signal<string | null>(storedName(globalThis.localStorage));
  /** The server's token, when it needs one (sessionStorage: this tab only). */
  token: string | undefined = initialToken();
  /** The operator id of the current connection (its hello), secret to it; null between connections. */
  clientId: string | null = null;
  readonly hello = new Signal<Hello | null>(null);
  readonly api = new Api({
    token: () => this.token,
    client: (wait) => this.operatorId(wait),
    unauthorized: (kind, reason, client) => this.unauthorized(kind, reason, client),
  });
  readonly state = new Signal<LiveState | null>(null);
  /** Who drives, as this tab shows it (from each state message). */
  readonly lease = new Signal<LeaseView | null>(null);
  /** This tab's request for control, while it waits. */
  readonly requests = new RequestTracker();
  /** When the newest state message arrived (`performance.now()` ms). */
  stateReceivedAt: number | null = null;
  /** The WebSocket's own state. */
  readonly socket = new Signal<SocketState>("connecting");
  /** The connection as the operator sees it: open only while state messages keep coming. */
  readonly connection = new Signal<ConnectionState>("connecting");
  /** Ticks 10 times a second, so that ages and staleness show while nothing arrives. */
  readonly clock = new Signal<number>(performance.now());
  /** The last state message on the current socket (null until one came). */
  private heartbeatAt: number | null = null;
  /** The server's clock against this page's, for the images' capture times. */
  private serverClock = new ClockOffset();
  readonly messages = new Signal<ServerMessage | null>(null);
  readonly camera = new LatestImage("image/jpeg");
  readonly costmap = new LatestImage("image/png");
  readonly settings = new Signal<Schemas["Settings"] | null>(null);
  /** What the operator has made so far (recordings, maps, goals), for the guide. */
  readonly progress = new Signal<Progress>({});
  readonly live: Live;
  private helloWaiters = new Set<(id: string | undefined) => void>();
  private tokenAsked: Promise<boolean> | null = null;
  private probing = false;

  constructor() {
    this.live = new Live(() => liveUrl(location, this.name.value ?? "guest", this.token), {
      onHello: (h) => {
        this.clientId = h.client;
        for (const w of [...this.helloWaiters]) w(h.client);
        this.hello.set(h);
      },
      onState: (s) => {
        const now = performance.now();
        this.heartbeatAt = now;
        this.stateReceivedAt = now;
        // The heartbeat's own time sets the clock for capture times.
        if (typeof s.server_time === "number") this.serverClock.sample(s.server_time, Date.now() / 1000);
        this.updateConnection(now);
        this.updateLease(s);
        this.state.set(s);
      },
      onMessage: (m) => {
        this.messages.set(m);
        if (m.type === "event") toast(m.message, m.level);
        if (m.type === "error") toast(m.reason, "error");
      },
      onImage: (f) => {
        const age = captureAge(f.capturedAt, Date.now() / 1000, this.serverClock.value);
        if (f.kind === BINARY_CAMERA) this.camera.push(f, performance.now(), age);
        if (f.kind === BINARY_COSTMAP) this.costmap.push(f, performance.now(), age);
      },
      onConnection: (c, opened) => {
        this.heartbeatAt = null;
        if (c !== "open") {
          // Every connection is a new operator session: the old id and any request end with it.
          this.clientId = null;
          this.requests.clear();
          if (this.hello.value) this.hello.set(null);
        }
        // Once lost, the connection stays "disconnected" through the reconnection attempts.
        this.socket.set(c === "connecting" && this.socket.value === "closed" ? "closed" : c);
        this.updateConnection(performance.now());
        // Refused before it opened: perhaps the token (the browser does not say); a REST call does.
        if (c === "closed" && !opened) this.probe();
      },
    });
    setInterval(() => {
      const now = performance.now();
      this.updateConnection(now);
      this.clock.set(now);
    }, 100);
    void this.refreshSettings();
  }

  /**
   * Connects: asks for the token first if the server needs one and this tab has none, then for the
   * operator's name on a first visit.
   */
  async start() {
    let tokenRequired = false;
    try {
      const health = (await (await fetch("/api/v1/health")).json()) as Schemas["Health"];
      tokenRequired = Boolean(health.token_required);
    } catch {
      // The server is not there yet: the connection retries, and a refusal asks for the token.
    }
    if (tokenRequired && !this.token) {
      await this.askForToken("This server listens beyond loopback: it needs its token (printed where it was started).");
    }
    if (!this.name.value) {
      const name = await askName(null, true);
      if (name) this.setName(name);
    }
    this.live.start();
  }

  /** Renames this operator (remembered); the connection starts over under the new name. */
  setName(name: string) {
    storeName(globalThis.localStorage, name);
    this.name.set(name);
    this.live.reconnect();
  }

  /** Lets the operator change the name. */
  async rename() {
    const name = await askName(this.name.value, false);
    if (name && name !== this.name.value) this.setName(name);
  }

  /** The operator id for a control call (see {@link Credentials.client}). */
  private operatorId(wait: boolean): Promise<string | undefined> {
    if (this.clientId || !wait) return Promise.resolve(this.clientId ?? undefined);
    return this.nextHello();
  }

  /** The next connection's operator id (undefined if none comes within {@link HELLO_WAIT_MS}). */
  private nextHello(): Promise<string | undefined> {
    return new Promise((resolve) => {
      const waiter = (id: string | undefined) => {
        clearTimeout(timer);
        this.helloWaiters.delete(waiter);
        resolve(id);
      };
      const timer = setTimeout(() => waiter(undefined), HELLO_WAIT_MS);
      this.helloWaiters.add(waiter);
    });
  }

  private async unauthorized(kind: "token" | "client", reason: string, client?: string): Promise<boolean> {
    if (kind === "client") {
      // The id came with a connection that has ended; the next one brings another.
      if (this.clientId && this.clientId !== client) return true;
      return (await this.nextHello()) !== undefined;
    }
    return this.askForToken(this.token ? "The server refused this tab's token (restarted with another?)." : reason);
  }

  /** Asks for the token (once at a time), keeps it for this tab; true once there is one that works. */
  askForToken(message: string): Promise<boolean> {
    this.tokenAsked ??= askToken(message, (t) => tokenWorks(t))
      .then((token) => {
        this.token = token;
        storeToken(globalThis.sessionStorage, token);
        if (this.socket.value !== "open") this.live.reconnect();
        return true;
      })
      .finally(() => (this.tokenAsked = null));
    return this.tokenAsked;
  }

  /** A REST call that says why the WebSocket was refused (a 401 asks for the token). */
  private probe() {
    if (this.probing || this.tokenAsked) return;
    this.probing = true;
    this.api
      .get("/control")
      .catch(() => undefined)
      .finally(() => (this.probing = false));
  }

  private updateLease(s: LiveState) {
    const before = this.lease.value;
    const outcome = this.requests.update(s.control, s.you);
    const view = leaseView(s.control, s.you, this.requests.waiting);
    if (outcome === "granted") toast("you have control now");
    if (outcome === "denied") toast(`${s.control.lease_holder} kept control`, "warn");
    if (before?.role === "driver" && view.role === "watcher") toast(`${s.control.lease_holder} has control now`, "warn");
    this.lease.set(view);
  }

  /** Sends a control message on the connection (a notice when there is none). */
  send(message: Parameters<Live["send"]>[0]): boolean {
    const sent = this.live.send(message);
    if (!sent) toast("not connected to the server", "error");
    return sent;
  }

  /** The robot as of `now`: live only while the connection and its odometry are fresh. */
  robot(now = performance.now()): RobotStatus {
    return robotStatus(this.state.value?.robot, this.connection.value, this.stateReceivedAt, now);
  }

  private updateConnection(now: number) {
    const c = connectionState(this.socket.value, this.heartbeatAt, now);
    if (c !== this.connection.value) this.connection.set(c);
  }

  async refreshSettings() {
    try {
      this.settings.set(await this.api.get<Schemas["Settings"]>("/settings"));
    } catch (e) {
      report(e);
    }
  }
}

/** Whether the server takes `token` (a network failure does not say no). */
async function tokenWorks(token: string): Promise<boolean> {
  try {
    const response = await fetch("/api/v1/control", { headers: { Authorization: `Bearer ${token}` } });
    return response.status !== 401;
  } catch {
    return true;
  }
}

const notices = new NoticeBoard();
let noticeTimer: ReturnType<typeof setTimeout> | undefined;

/** Draws the notices (a few at most, each once with its repeat count) and arms their expiry. */
function renderNotices() {
  const box = document.getElementById("toasts");
  if (!box) return;
  const now = performance.now();
  notices.expire(now);
  const shown = new Map<string, HTMLElement>();
  for (const child of box.querySelectorAll<HTMLElement>(".toast")) shown.set(child.dataset.id ?? "", child);
  const items = notices.visible.map((n) => {
    let item = shown.get(String(n.id));
    if (!item) {
      item = document.createElement("div");
      item.className = `toast ${n.level}`;
      item.dataset.id = String(n.id);
      item.title = "Click to dismiss";
      item.addEventListener("click", () => {
        notices.dismiss(n.id);
        renderNotices();
      });
    }
    item.textContent = noticeText(n);
    item.dataset.count = String(n.count);
    return item;
  });
  box.replaceChildren(...items);
  clearTimeout(noticeTimer);
  const next = notices.nextExpiry;
  if (next !== undefined) noticeTimer = setTimeout(renderNotices, Math.max(0, next - now) + 20);
}

/**
 * A short message in the corner. The same text again within a few seconds raises the first one's
 * repeat count instead of another notice, and only a few show at once.
 */
export function toast(text: string, level = "info") {
  notices.push(text, level, performance.now());
  renderNotices();
}

export function report(e: unknown) {
  toast(e instanceof Error ? e.message : String(e), "error");
}

export function el<T extends HTMLElement = HTMLElement>(id: string): T {
  const found = document.getElementById(id);
  if (!found) throw new Error(`#${id} is missing from the page`);
  return found as T;
}

/** Draws an image scaled into a canvas, keeping its pixel size as the canvas size. */
export function drawImage(canvas: HTMLCanvasElement, bitmap: ImageBitmap | null) {
  const ctx = canvas.getContext("2d");
  if (!ctx || !bitmap) return;
  if (canvas.width !== bitmap.width || canvas.height !== bitmap.height) {
    canvas.width = bitmap.width;
    canvas.height = bitmap.height;
  }
  ctx.drawImage(bitmap, 0, 0);
}

/**
 * Keeps an image's age badge current ("0.4 s", "stale 6.2 s"); the image's box is marked stale
 * too (drawn dimmed), as is everything while the connection is not fresh.
 */
export function showAge(app: App, image: LatestImage, badge: HTMLElement, label: string, box?: HTMLElement) {
  const update = () => {
    const age = imageAge(image.receivedAt, performance.now(), image.ageAtArrival);
    const b = ageBadge(age);
    const stale = b.stale || app.connection.value !== "open";
    badge.textContent = `${label} ${b.text}`;
    badge.dataset.stale = String(stale);
    if (box) box.dataset.stale = String(stale && image.receivedAt !== null);
  };
  app.clock.subscribe(update);
  image.updates.subscribe(update);
  update();
}

/** An empty list's message as a list item (or paragraph), its link switching views. */
export function emptyState(state: EmptyState, show: (view: string) => void, tag: "li" | "p" = "li"): HTMLElement {
  const item = document.createElement(tag);
  item.className = "empty";
  item.append(state.text);
  if (state.link) {
    const { view, label } = state.link;
    const a = document.createElement("a");
    a.href = `#${view}`;
    a.textContent = label;
    a.dataset.view = view;
    a.addEventListener("click", (e) => {
      e.preventDefault();
      show(view);
    });
    item.append(" ", a);
  }
  return item;
}
