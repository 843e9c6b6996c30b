// The viewer's pure parts (node --test): label placement, the key store, scope checks.
import { test } from "node:test";
import assert from "node:assert/strict";

import { declutter } from "../src/labels.js";
import { Access, ApiError, KeyStore, makeApi } from "../src/keys.js";

function rng(seed) {
  let s = seed >>> 0;
  return () => ((s = (s * 1664525 + 1013904223) >>> 0) / 2 ** 32);
}

test("placed labels never overlap, whatever the crowd", () => {
  const r = rng(7);
  for (let round = 0; round < 50; round++) {
    const items = Array.from({ length: 200 }, (_, i) => ({ id: `c${i}`, x: r() * 800, y: 40 + r() * 500, w: 40 + r() * 60, h: 18 }));
    const placed = declutter(items, 60, 2, 2);
    assert.ok(placed.length > 10 && placed.length <= 60);
    for (let i = 0; i < placed.length; i++) {
      for (let j = i + 1; j < placed.length; j++) {
        const a = placed[i], b = placed[j];
        assert.ok(!(a.l < b.r && b.l < a.r && a.t < b.b && b.t < a.b), `${a.id} overlaps ${b.id}`);
      }
      // each stays above its anchor, centred on it
      assert.ok(Math.abs((placed[i].l + placed[i].r) / 2 - placed[i].x) < 1e-9);
      assert.ok(placed[i].b <= placed[i].y + 1e-9 && placed[i].lift <= 2);
    }
  }
});

test("labels earlier in the list win; a crowded one is lifted, then dropped", () => {
  const same = (id) => ({ id, x: 100, y: 100, w: 50, h: 18 });
  const placed = declutter([same("near"), same("mid"), same("far"), same("farther")], 60, 2, 2);
  assert.deepEqual(placed.map((p) => [p.id, p.lift]), [["near", 0], ["mid", 1], ["far", 2]]);
  const apart = declutter([same("a"), { ...same("b"), x: 200 }], 60, 2, 0);
  assert.deepEqual(apart.map((p) => p.lift), [0, 0]);
  assert.equal(declutter([same("a"), { ...same("b"), x: 200 }], 1).length, 1);
});

class MemoryStorage {
  constructor() { this.m = new Map(); }
  getItem(k) { return this.m.has(k) ? this.m.get(k) : null; }
  setItem(k, v) { this.m.set(k, String(v)); }
  removeItem(k) { this.m.delete(k); }
}

test("a key in the page URL goes to session storage and out of the URL", () => {
  const storage = new MemoryStorage();
  const keys = new KeyStore(storage);
  const calls = [];
  const history = { state: null, replaceState: (s, t, url) => calls.push(url) };
  assert.equal(keys.adoptFromUrl({ href: "http://h:1/?encoding=f32&key=s3cret#x" }, history), true);
  assert.equal(keys.key, "s3cret");
  assert.deepEqual(calls, ["/?encoding=f32#x"]);
  assert.equal(keys.adoptFromUrl({ href: "http://h:1/?encoding=f32" }, history), false);
  assert.equal(calls.length, 1);
  keys.adoptFromUrl({ href: "http://h:1/?key=" }, history); // an empty key: dropped, the old kept
  assert.deepEqual(calls[1], "/");
  assert.equal(keys.key, "s3cret");
  keys.clear();
  assert.equal(keys.key, "");
});

test("scopes nest, and a denied control says which scope it needs", () => {
  const a = new Access();
  const el = { disabled: false, attrs: { title: "the original" }, classList: { toggle() {} },
    getAttribute(k) { return this.attrs[k] ?? null; }, setAttribute(k, v) { this.attrs[k] = v; }, removeAttribute(k) { delete this.attrs[k]; } };
  a.gate(el, "control", "gesturing");
  assert.equal(el.disabled, true);
  assert.match(el.attrs.title, /waiting for the server/);
  a.set({ scopes: ["stream"], keys_required: true, principal: "key:1" });
  assert.equal(el.disabled, true);
  assert.equal(el.attrs.title, "gesturing needs an API key with scope 'control' (this key has: stream)");
  a.set({ scopes: ["stream", "control", "admin"], keys_required: true });
  assert.equal(el.disabled, false);
  assert.equal(el.attrs.title, "the original");
  assert.ok(a.allows("stream") && a.allows("admin"));
  a.set({ scopes: ["admin"] }); // admin alone allows everything below it
  assert.ok(a.allows("stream") && a.allows("control"));
});

test("requests carry the key in a header and fail with the server's code", async () => {
  const storage = new MemoryStorage();
  const keys = new KeyStore(storage);
  keys.set("k1");
  const seen = [];
  globalThis.fetch = async (path, init) => {
    seen.push([path, init.headers.Authorization]);
    if (path === "/down") throw new TypeError("Failed to fetch");
    const body = path === "/bad" ? { error: { code: "forbidden", message: "no" } } : { ok: 1 };
    return { ok: path !== "/bad", status: path === "/bad" ? 403 : 200, headers: { get: () => "application/json" }, json: async () => body };
  };
  const api = makeApi(keys);
  assert.deepEqual(await api("GET", "/good"), { ok: 1 });
  await assert.rejects(api("GET", "/bad"), (e) => e instanceof ApiError && e.status === 403 && e.code === "forbidden");
  await assert.rejects(api("GET", "/down"), (e) => e.status === 0 && e.code === "unreachable" && e.cause === "Failed to fetch");
  assert.deepEqual(seen.map((s) => s[1]), ["Bearer k1", "Bearer k1", "Bearer k1"]);
});
