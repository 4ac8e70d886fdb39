import { describe, expect, it } from "vitest";
import { Api, ApiError, isClientRefusal } from "../src/api/client";
import type { Credentials } from "../src/api/client";

interface Sent {
  url: string;
  method: string;
  headers: Record<string, string>;
  body?: string;
}

/** A fetch that answers from a list and records what was sent. */
function server(answers: Array<[number, unknown]>) {
  const sent: Sent[] = [];
  const fetcher = (async (url: string, init: RequestInit) => {
    sent.push({ url, method: String(init.method), headers: init.headers as Record<string, string>, body: init.body as string | undefined });
    const [status, body] = answers.shift() ?? [200, {}];
    return new Response(status === 204 ? null : JSON.stringify(body), { status, headers: { "content-type": "application/json" } });
  }) as unknown as typeof fetch;
  return { sent, fetcher };
}

function credentials(over: Partial<Credentials> & { id?: string; tokenValue?: string } = {}) {
  const log: string[] = [];
  const c: Credentials = {
    token: () => over.tokenValue,
    client: async (wait) => {
      log.push(wait ? "wait" : "now");
      return over.id;
    },
    unauthorized: over.unauthorized ?? (async () => false),
  };
  return { c, log };
}

describe("REST calls", () => {
  it("name the operator by the hello's id on control calls only, waiting for it", async () => {
    const { sent, fetcher } = server([[200, { ok: 1 }], [200, { engaged: true }]]);
    const { c, log } = credentials({ id: "0123456789abcdef0123456789abcdef" });
    const api = new Api(c, fetcher);
    await api.get("/control");
    await api.post("/sim/reset");
    expect(sent[0].headers["X-Client-Id"]).toBeUndefined();
    expect(sent[1].headers["X-Client-Id"]).toBe("0123456789abcdef0123456789abcdef");
    expect(sent[1].url).toBe("/api/v1/sim/reset");
    expect(log).toEqual(["wait"]);
  });
  it("an urgent call (the e-stop) does not wait for a hello, and goes without an id if none", async () => {
    const { sent, fetcher } = server([[200, {}]]);
    const { c, log } = credentials({});
    await new Api(c, fetcher).post("/estop", { engaged: true }, { urgent: true });
    expect(log).toEqual(["now"]);
    expect(sent[0].headers["X-Client-Id"]).toBeUndefined();
    expect(JSON.parse(sent[0].body ?? "")).toEqual({ engaged: true });
  });
  it("carry the token as a bearer, and in addresses for images", async () => {
    const { sent, fetcher } = server([[200, []]]);
    const api = new Api(credentials({ tokenValue: "secret token" }).c, fetcher);
    await api.get("/maps");
    expect(sent[0].headers.Authorization).toBe("Bearer secret token");
    expect(api.url("/goals/3/mask")).toBe("/api/v1/goals/3/mask?token=secret%20token");
  });
  it("a 401 for the token asks again and retries with the new one", async () => {
    let token = "old";
    const kinds: string[] = [];
    const { sent, fetcher } = server([
      [401, { error: "unauthorized", reason: "this server listens beyond loopback: every request but /api/v1/health needs its token" }],
      [200, { fine: true }],
    ]);
    const c: Credentials = {
      token: () => token,
      client: async () => "id",
      unauthorized: async (kind) => {
        kinds.push(kind);
        token = "new";
        return true;
      },
    };
    expect(await new Api(c, fetcher).post("/navigation/stop")).toEqual({ fine: true });
    expect(kinds).toEqual(["token"]);
    expect(sent.map((s) => s.headers.Authorization)).toEqual(["Bearer old", "Bearer new"]);
  });
  it("a 401 for an operator id from an ended connection retries with the new connection's", async () => {
    let id = "a".repeat(32);
    const kinds: string[] = [];
    const { sent, fetcher } = server([
      [401, { error: "unauthorized", reason: "unknown X-Client-Id: operator ids are issued by the server" }],
      [204, null],
    ]);
    const c: Credentials = {
      token: () => undefined,
      client: async () => id,
      unauthorized: async (kind, _reason, client) => {
        kinds.push(`${kind}:${client}`);
        id = "b".repeat(32);
        return true;
      },
    };
    await new Api(c, fetcher).del("/goals/1");
    expect(kinds).toEqual([`client:${"a".repeat(32)}`]);
    expect(sent.map((s) => s.headers["X-Client-Id"])).toEqual(["a".repeat(32), "b".repeat(32)]);
  });
  it("errors carry the server's code and reason", async () => {
    const { fetcher } = server([[507, { error: "insufficient_storage", reason: "the disk has 10 MiB free" }]]);
    const error = await new Api(credentials({ id: "x" }).c, fetcher).post("/recordings", {}).catch((e) => e);
    expect(error).toBeInstanceOf(ApiError);
    expect(error).toMatchObject({ status: 507, code: "insufficient_storage", message: "the disk has 10 MiB free" });
  });
  it("gives up after a refused retry", async () => {
    const refusal: [number, unknown] = [401, { error: "unauthorized", reason: "needs its token" }];
    const { sent, fetcher } = server([refusal, refusal, refusal, refusal]);
    const c = credentials({ unauthorized: async () => true }).c;
    const error = await new Api(c, fetcher).get("/control").catch((e) => e);
    expect(error).toMatchObject({ status: 401 });
    expect(sent).toHaveLength(3);
  });
  it("tells a refused id from a refused token", () => {
    expect(isClientRefusal("unknown X-Client-Id: operator ids are issued by the server")).toBe(true);
    expect(isClientRefusal("every request but /api/v1/health needs its token")).toBe(false);
  });
});
