import { describe, expect, it } from "vitest";
import { MAX_NAME, liveUrl, nameProblem, storeName, storeToken, storedName, storedToken, tokenFromAddress, withToken } from "../src/operator";

class MemoryStorage {
  items = new Map<string, string>();
  getItem(k: string) {
    return this.items.get(k) ?? null;
  }
  setItem(k: string, v: string) {
    this.items.set(k, v);
  }
  removeItem(k: string) {
    this.items.delete(k);
  }
}

describe("the operator's name", () => {
  it("takes what the server takes: 1 to 40 printable characters, not only spaces", () => {
    expect(nameProblem("Ada")).toBeNull();
    expect(nameProblem("  Ada Lovelace ")).toBeNull();
    expect(nameProblem("é".repeat(MAX_NAME))).toBeNull();
    expect(nameProblem("")).not.toBeNull();
    expect(nameProblem("   ")).not.toBeNull();
    expect(nameProblem("x".repeat(MAX_NAME + 1))).not.toBeNull();
    expect(nameProblem("a\u0007b")).not.toBeNull();
  });
  it("is kept (trimmed) and a stored one the server would refuse counts as none", () => {
    const storage = new MemoryStorage();
    expect(storedName(storage)).toBeNull();
    storeName(storage, "  Ada ");
    expect(storedName(storage)).toBe("Ada");
    storage.setItem("mnav-name", "   ");
    expect(storedName(storage)).toBeNull();
    expect(storedName(undefined)).toBeNull();
  });
});

describe("the token", () => {
  it("is kept per tab and removable", () => {
    const session = new MemoryStorage();
    expect(storedToken(session)).toBeNull();
    storeToken(session, "0123456789abcdef0123");
    expect(storedToken(session)).toBe("0123456789abcdef0123");
    storeToken(session, null);
    expect(storedToken(session)).toBeNull();
  });
  it("comes out of the page's address", () => {
    expect(tokenFromAddress("?token=abc&x=1")).toEqual({ token: "abc", search: "?x=1" });
    expect(tokenFromAddress("?token=a%2Bb")).toEqual({ token: "a+b", search: "" });
    expect(tokenFromAddress("")).toEqual({ token: null, search: "" });
  });
  it("goes into addresses that cannot send headers, percent-encoded", () => {
    expect(withToken("/api/v1/sim/floorplan.png", undefined)).toBe("/api/v1/sim/floorplan.png");
    expect(withToken("/api/v1/maps/1/frames/0/image", "a+b c")).toBe("/api/v1/maps/1/frames/0/image?token=a%2Bb%20c");
    expect(withToken("/x?map=1", "t")).toBe("/x?map=1&token=t");
  });
});

describe("the WebSocket address", () => {
  it("names the operator and carries the token; the server issues the id (no client=)", () => {
    const url = new URL(liveUrl({ protocol: "http:", host: "127.0.0.1:8080" }, "Ada L.", "tok&en"));
    expect(url.protocol).toBe("ws:");
    expect(url.pathname).toBe("/api/v1/ws");
    expect(url.searchParams.get("name")).toBe("Ada L.");
    expect(url.searchParams.get("token")).toBe("tok&en");
    expect(url.searchParams.has("client")).toBe(false);
    const plain = new URL(liveUrl({ protocol: "https:", host: "robot.local" }, "Bo"));
    expect(plain.protocol).toBe("wss:");
    expect([...plain.searchParams.keys()]).toEqual(["name"]);
  });
});
