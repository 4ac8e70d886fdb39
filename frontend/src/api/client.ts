// The server's REST API and WebSocket, typed from the OpenAPI document the server generates
// (src/api/openapi.json → schema.ts by `npm run gen`).
import { withToken } from "../operator";
import type { components } from "./schema";

export type Schemas = components["schemas"];
export type ServerMessage = Schemas["ServerMessage"];
export type ClientMessage = Schemas["ClientMessage"];
export type LiveState = Schemas["LiveState"];

/** The first byte of a binary WebSocket message (see `BinaryKind` in shared/src/api.rs). */
export const BINARY_CAMERA = 1;
export const BINARY_COSTMAP = 2;

/** An error the server explained. */
export class ApiError extends Error {
  constructor(
    public status: number,
    public code: string,
    reason: string,
  ) {
    super(reason);
  }
}

/** Whose calls these are: what the API client asks the page. */
export interface Credentials {
  /** The server's token, if this tab has one. */
  token(): string | undefined;
  /**
   * The operator id the server issued this tab's connection (its hello), for control calls;
   * `wait`: wait a little for a hello still to come. Undefined: none (the call is anonymous).
   */
  client(wait: boolean): Promise<string | undefined>;
  /**
   * A 401: the token is missing or wrong (`token`), or the operator id is no longer known
   * (`client`: the connection it came with ended). Resolves true when the call may be retried
   * (a new token was given, a new hello came).
   */
  unauthorized(kind: "token" | "client", reason: string, client?: string): Promise<boolean>;
}

/** Credentials of a page without a server connection: anonymous, no token (tests, tools). */
export const ANONYMOUS: Credentials = {
  token: () => undefined,
  client: async () => undefined,
  unauthorized: async () => false,
};

/** Options of one call. */
export interface CallOptions {
  /** Send at once with the id there is, not waiting for a hello (engaging the e-stop). */
  urgent?: boolean;
}

/** Whether a 401's reason is about the operator id (else it is about the token). */
export function isClientRefusal(reason: string): boolean {
  return /x-client-id|operator id/i.test(reason);
}

export class Api {
  constructor(
    private credentials: Credentials = ANONYMOUS,
    private fetcher: typeof fetch = (...args) => fetch(...args),
  ) {}

  async call<T>(method: string, path: string, body?: unknown, options: CallOptions = {}): Promise<T> {
    // Control actions (every method but GET) name this tab's operator; reading needs no id.
    const control = method !== "GET";
    for (let attempt = 0; ; attempt++) {
      const headers: Record<string, string> = {};
      if (control) {
        const client = await this.credentials.client(!options.urgent);
        if (client) headers["X-Client-Id"] = client;
      }
      const token = this.credentials.token();
      if (token) headers.Authorization = `Bearer ${token}`;
      if (body !== undefined) headers["Content-Type"] = "application/json";
      const response = await this.fetcher(`/api/v1${path}`, {
        method,
        headers,
        body: body === undefined ? undefined : JSON.stringify(body),
      });
      if (response.ok) {
        if (response.status === 204) return undefined as T;
        return (await response.json()) as T;
      }
      let code = "internal";
      let reason = `${response.status} ${response.statusText}`;
      try {
        const e = (await response.json()) as Schemas["ApiErrorBody"];
        code = e.error;
        reason = e.reason;
      } catch {
        // Not our error body (a proxy?): keep the status line.
      }
      if (response.status === 401 && attempt < 2) {
        const kind = control && headers["X-Client-Id"] && isClientRefusal(reason) ? "client" : "token";
        if (await this.credentials.unauthorized(kind, reason, headers["X-Client-Id"])) continue;
      }
      throw new ApiError(response.status, code, reason);
    }
  }

  /** An API address for `<img src>` and the like, which send no headers: the token goes in it. */
  url(path: string): string {
    return withToken(`/api/v1${path}`, this.credentials.token());
  }

  get<T>(path: string) {
    return this.call<T>("GET", path);
  }
  post<T>(path: string, body?: unknown, options?: CallOptions) {
    return this.call<T>("POST", path, body, options);
  }
  put<T>(path: string, body: unknown) {
    return this.call<T>("PUT", path, body);
  }
  del(path: string) {
    return this.call<void>("DELETE", path);
  }
}

/** A binary message: kind, sequence number, capture time and the image file. */
export interface BinaryFrame {
  kind: number;
  sequence: number;
  /** When the camera took the frame the image shows (Unix seconds, the server's clock), if sent. */
  capturedAt?: number;
  payload: Uint8Array;
}

const startsWith = (bytes: Uint8Array, at: number, magic: number[]) => magic.every((b, i) => bytes[at + i] === b);
/** Whether an image file (JPEG or PNG) starts at `at`. */
const imageAt = (bytes: Uint8Array, at: number) =>
  startsWith(bytes, at, [0xff, 0xd8, 0xff]) || startsWith(bytes, at, [0x89, 0x50, 0x4e, 0x47]);

/**
 * `[kind, sequence (u64 LE), capture time (f64 LE, Unix seconds), image]` (see `BinaryKind` in
 * shared/src/api.rs); a server from before the capture time sent `[kind, sequence, image]`, told
 * apart by where the image file starts.
 */
export function parseBinary(data: ArrayBuffer): BinaryFrame | null {
  if (data.byteLength < 9) return null;
  const view = new DataView(data);
  const bytes = new Uint8Array(data);
  const kind = view.getUint8(0);
  // Sequence numbers stay far below 2^53.
  const sequence = Number(view.getBigUint64(1, true));
  if (data.byteLength >= 17 && (imageAt(bytes, 17) || !imageAt(bytes, 9))) {
    return { kind, sequence, capturedAt: view.getFloat64(9, true), payload: new Uint8Array(data, 17) };
  }
  return { kind, sequence, payload: new Uint8Array(data, 9) };
}

export type Hello = Extract<ServerMessage, { type: "hello" }>;

export interface LiveHandlers {
  /** The connection's first message: the operator id the server issued it (new on each connection). */
  onHello(hello: Hello): void;
  onState(state: LiveState): void;
  onMessage(message: ServerMessage): void;
  onImage(frame: BinaryFrame): void;
  /** `opened`: whether a closed socket had opened (a refused upgrade closes before). */
  onConnection(state: "connecting" | "open" | "closed", opened?: boolean): void;
}

/** The WebSocket, reconnecting by itself (backing off to 5 s); `address` is read at each (re)connection. */
export class Live {
  private socket?: WebSocket;
  private retry = 250;
  private closed = true;
  private timer?: ReturnType<typeof setTimeout>;

  constructor(
    private address: () => string,
    private handlers: LiveHandlers,
  ) {}

  /** Connects (once; later calls do nothing while it runs). */
  start() {
    if (!this.closed) return;
    this.closed = false;
    this.connect();
  }

  /** Connects again at once (another name or token): the server issues a new operator id. Not before {@link start}. */
  reconnect() {
    if (this.closed) return;
    clearTimeout(this.timer);
    this.retry = 250;
    const old = this.socket;
    this.socket = undefined;
    if (old) {
      old.onclose = null;
      old.onmessage = null;
      old.close();
      this.handlers.onConnection("closed", true);
    }
    this.connect();
  }

  private connect() {
    this.timer = undefined;
    this.handlers.onConnection("connecting");
    const socket = new WebSocket(this.address());
    socket.binaryType = "arraybuffer";
    let opened = false;
    socket.onopen = () => {
      opened = true;
      this.retry = 250;
      this.handlers.onConnection("open");
    };
    socket.onmessage = (event) => {
      if (typeof event.data === "string") {
        const message = JSON.parse(event.data) as ServerMessage;
        if (message.type === "state") this.handlers.onState(message);
        else if (message.type === "hello") this.handlers.onHello(message);
        else this.handlers.onMessage(message);
      } else {
        const frame = parseBinary(event.data as ArrayBuffer);
        if (frame) this.handlers.onImage(frame);
      }
    };
    socket.onclose = () => {
      if (this.socket !== socket) return;
      this.handlers.onConnection("closed", opened);
      if (this.closed) return;
      this.timer = setTimeout(() => this.connect(), this.retry);
      this.retry = Math.min(this.retry * 2, 5000);
    };
    this.socket = socket;
  }

  send(message: ClientMessage): boolean {
    if (this.socket?.readyState !== WebSocket.OPEN) return false;
    this.socket.send(JSON.stringify(message));
    return true;
  }

  close() {
    this.closed = true;
    clearTimeout(this.timer);
    this.socket?.close();
  }
}
