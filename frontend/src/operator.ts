// Who this tab is to the server: the operator's name (asked once, kept in localStorage, shown to
// the others) and the server's token (off loopback; asked once per tab, kept in sessionStorage).
// The operator id itself is the server's: it comes in the WebSocket's hello, new on every
// connection, and is never stored.

/** localStorage: the operator's name. */
export const NAME_KEY = "mnav-name";
/** sessionStorage: the server's token (this tab only). */
export const TOKEN_KEY = "mnav-token";
/** Longest name the server takes (characters). */
export const MAX_NAME = 40;

type Store = Pick<Storage, "getItem" | "setItem" | "removeItem">;

/** Why a name would be refused (the server's rule: 1 to 40 printable characters, not only spaces), or null. */
export function nameProblem(name: string): string | null {
  const trimmed = name.trim();
  if (!trimmed) return "Type a name (the others see who drives by it).";
  if ([...trimmed].length > MAX_NAME) return `At most ${MAX_NAME} characters.`;
  // eslint-disable-next-line no-control-regex
  if (/[\u0000-\u001f\u007f-\u009f]/.test(trimmed)) return "Letters, digits, spaces and punctuation only.";
  return null;
}

function read(storage: Store | undefined, key: string): string | null {
  try {
    return storage?.getItem(key) ?? null;
  } catch {
    return null;
  }
}

function write(storage: Store | undefined, key: string, value: string | null) {
  try {
    if (value === null) storage?.removeItem(key);
    else storage?.setItem(key, value);
  } catch {
    // Private mode without storage: asked again next time.
  }
}

/** The stored name, if it is one the server takes. */
export function storedName(storage: Store | undefined): string | null {
  const name = read(storage, NAME_KEY);
  return name !== null && nameProblem(name) === null ? name.trim() : null;
}

export function storeName(storage: Store | undefined, name: string) {
  write(storage, NAME_KEY, name.trim());
}

export function storedToken(storage: Store | undefined): string | null {
  const token = read(storage, TOKEN_KEY);
  return token ? token : null;
}

export function storeToken(storage: Store | undefined, token: string | null) {
  write(storage, TOKEN_KEY, token ? token.trim() : null);
}

/**
 * The WebSocket's address: `/api/v1/ws?name=…` (and `&token=…` when the server needs one). The
 * server issues the operator id; the page names none.
 */
export function liveUrl(where: { protocol: string; host: string }, name: string, token?: string | null): string {
  const scheme = where.protocol === "https:" ? "wss" : "ws";
  const query = new URLSearchParams({ name });
  if (token) query.set("token", token);
  return `${scheme}://${where.host}/api/v1/ws?${query}`;
}

/** An API address for an element that cannot send headers (`<img src>`): the token as `?token=`. */
export function withToken(url: string, token?: string | null): string {
  if (!token) return url;
  return `${url}${url.includes("?") ? "&" : "?"}token=${encodeURIComponent(token)}`;
}

/** A `?token=` in the page's address (a link someone was sent), and the address without it. */
export function tokenFromAddress(search: string): { token: string | null; search: string } {
  const query = new URLSearchParams(search);
  const token = query.get("token");
  query.delete("token");
  const rest = query.toString();
  return { token: token || null, search: rest ? `?${rest}` : "" };
}
