// Drive the viewer's control-room features in headless Chromium (Debian's /usr/bin/chromium
// through playwright-core, SwiftShader WebGL) and report what the page did, as one JSON
// object on stdout. Run by tests/clients/test_viewer_browser.py against a real
// `posecast serve`; usable by hand too:
//
//   node clients/web/e2e/controlroom.mjs '{"scenario": "keys", "url": "http://127.0.0.1:8765/", ...}'
//
// Scenarios (option "scenario"):
//   keys         a server with API keys: the key prompt (a wrong key, then a stream-only key:
//                controls disabled with their reasons), then an admin key given once in the
//                URL (removed from it); add a character by clicking the floor, edit it,
//                delete another; record (to its end, and stopped early) and download BVH
//                and USD; a gesture's block on the timeline; labels, rings, camera.
//                Options: streamKey, adminKey, wrongKey, floor {x, z}, gestureCharacter,
//                deleteCharacter, artifacts (folder for screenshots and downloads).
//   unreachable  the page's files served from `static` (a folder) at `url`, where no server
//                listens: the banner saying so.
//   crowd        a big crowd: frame rate and the time the page spends per frame, level of
//                detail, labels, for `seconds`.
//   recovery     the server goes away and comes back: the driver prints {"event": "streaming"}
//                and waits for a line on stdin (the caller stops the server), prints
//                {"event": "banner"} once the page says the server is gone and waits for
//                another line (the caller starts it again on the same port), then reports
//                whether the page streams again on its own.
import { mkdtempSync, readFileSync, rmSync, existsSync } from "node:fs";
import { tmpdir } from "node:os";
import { extname, join } from "node:path";
import { chromium } from "playwright-core";

const opts = {
  executable: "/usr/bin/chromium", timeoutMs: 30000, artifacts: ".", seconds: 6,
  floor: { x: 3.2, z: 2.4 }, gestureCharacter: "demo03", lexeme: "wave", deleteCharacter: "demo06",
  ...JSON.parse(process.argv[2] || "{}"),
};
const ARGS = [
  "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
  "--disable-background-networking", "--disable-component-update", "--disable-sync",
  "--no-first-run", "--disable-quic", "--disable-dev-shm-usage",
];
const report = { ok: false, console: [], steps: {} };
const t0 = Date.now();
const step = (name, value = {}) => {
  report.steps[name] = { ms: Date.now() - t0, ...value };
};
const shot = async (page, name) => {
  const path = join(opts.artifacts, name);
  await page.screenshot({ path });
  return path;
};
const P = (page, fn, arg) => page.evaluate(fn, arg);
const until = (page, fn, arg, timeout = opts.timeoutMs) => page.waitForFunction(fn, arg, { timeout, polling: 100 });

/** What the page shows of its layout: label rectangles (overlaps), rings inside the view. */
async function layout(page) {
  return P(page, () => {
    const p = window.__posecast;
    const labels = p.labels();
    const overlaps = [];
    for (let i = 0; i < labels.length; i++) {
      for (let j = i + 1; j < labels.length; j++) {
        const a = labels[i], b = labels[j];
        if (a.left < b.right && b.left < a.right && a.top < b.bottom && b.top < a.bottom) overlaps.push([a.id, b.id]);
      }
    }
    return { labels: labels.length, overlaps, rings: p.ringBoxes(), stage: p.stageBox(), lod: p.lod, characters: p.characters.length };
  });
}

async function keysScenario(page) {
  // 1. no key: the page asks for one
  await page.goto(opts.url);
  await page.waitForSelector("#key-dialog[open]");
  step("prompted", { text: await page.textContent("#key-dialog .why") });
  report.shots = { prompt: await shot(page, "viewer-key-prompt.png") };
  // 2. a wrong key: asked again, saying it was refused
  await page.fill("#key-input", opts.wrongKey);
  await page.click("#key-ok");
  await until(page, () => /refused/.test(document.querySelector("#key-dialog[open] .error")?.textContent || ""));
  step("wrong key", { error: await page.textContent("#key-dialog .error") });
  // 3. a stream-only key: streaming, control off (no retries), controls disabled with reasons
  await page.fill("#key-input", opts.streamKey);
  await page.click("#key-ok");
  await until(page, () => window.__posecast && window.__posecast.frames >= 10 && document.querySelectorAll("#gestures button").length > 0);
  await page.waitForTimeout(3000); // time for any retry loop to show itself
  const gates = await P(page, () => {
    const g = (sel) => {
      const e = document.querySelector(sel);
      return e ? { disabled: e.disabled, title: e.getAttribute("title") || "" } : null;
    };
    return {
      gesture: g("#gestures button"), bml: g("#send-bml"), add: g("#crowd-add"), edit: g("#crowd-edit"),
      record: g("#rec-start"), disc: { denied: document.querySelector("#disc").classList.contains("denied"), title: document.querySelector("#disc").title },
    };
  });
  report.streamKey = {
    gates,
    url: page.url(),
    stored: await P(page, () => sessionStorage.getItem("posecast.key")),
    access: await P(page, () => window.__posecast.access),
    controlStatus: await P(page, () => window.__posecast.controlStatus),
    log: await P(page, () => window.__posecast.log),
  };
  report.shots.streamKey = await shot(page, "viewer-stream-key.png");
  step("stream key");

  // 4. an admin key once in the URL: taken, and the URL rewritten without it
  await page.goto(`${opts.url}?key=${encodeURIComponent(opts.adminKey)}`);
  await until(page, () => window.__posecast && window.__posecast.frames >= 10 && window.__posecast.access.known);
  report.adminKey = {
    url: page.url(),
    stored: await P(page, () => sessionStorage.getItem("posecast.key")),
    access: await P(page, () => window.__posecast.access),
    controlStatus: await P(page, () => window.__posecast.controlStatus),
  };
  step("admin key");
  report.layout = await layout(page);
  report.shots.crowd = await shot(page, "viewer-control-room.png");

  // 5. add a character by clicking the floor
  await page.click('.tabs button[data-tab="crowd"]');
  await page.click("#crowd-add");
  const at = await P(page, ({ x, z }) => window.__posecast.screenOfFloor(x, z), opts.floor);
  await page.mouse.move(at.x - 20, at.y - 10);
  await page.mouse.move(at.x, at.y);
  await page.mouse.click(at.x, at.y);
  await until(page, () => /Placed at/.test(document.querySelector("#f-hint").textContent));
  await page.fill("#f-name", "Zoe");
  await page.selectOption("#f-preset", "calm");
  await page.fill("#f-heading", "90");
  await page.selectOption("#f-lod", "1");
  await page.click("#f-fields summary");
  await page.fill("#pf-supplemental_rate", "0.5");
  const form = await P(page, () => ({ x: Number(document.querySelector("#f-x").value), z: Number(document.querySelector("#f-z").value) }));
  report.shots.placing = await shot(page, "viewer-add-character.png");
  await page.click("#f-save");
  await until(page, () => window.__posecast.lastCreated && window.__posecast.characters.some((c) => c.id === window.__posecast.lastCreated.id));
  const created = await P(page, () => window.__posecast.lastCreated);
  await until(page, (id) => window.__posecast.selected === id && window.__posecast.rootOf(id) !== null, created.id);
  await page.waitForTimeout(500);
  report.created = { clickedAt: at, form, id: created.id, root: await P(page, (id) => window.__posecast.rootOf(id), created.id) };
  step("created", report.created);

  // 6. edit it: a new name and heading
  await page.click("#crowd-edit");
  await until(page, () => !document.querySelector("#char-form").hidden && document.querySelector("#f-save").textContent === "Save");
  report.created.editForm = await P(page, () => ({
    name: document.querySelector("#f-name").value, heading: document.querySelector("#f-heading").value,
    preset: document.querySelector("#f-preset").value, lod: document.querySelector("#f-lod").value,
    supplemental: document.querySelector("#pf-supplemental_rate").value,
  }));
  await page.fill("#f-name", "Zoe B");
  await page.fill("#f-heading", "-45");
  await page.click("#f-save");
  await until(page, (id) => window.__posecast.log.some((e) => e.kind === "admin" && e.text === `updated Zoe B (${id})`), created.id);
  // the new name reaches the list and the label (from the REST API: the stream's table
  // keeps the name a character was added with)
  await until(page, (id) => window.__posecast.characters.some((c) => c.id === id && c.name === "Zoe B") &&
    [...document.querySelectorAll("#labels .label")].some((l) => l.dataset.id === id && l.textContent.includes("Zoe B")), created.id, 15000);
  step("edited");

  // 7. delete another (two clicks: the second confirms)
  await P(page, (id) => window.__posecast.select(id), opts.deleteCharacter);
  await page.click("#crowd-delete");
  await page.click("#crowd-delete");
  await until(page, (id) => !window.__posecast.characters.some((c) => c.id === id), opts.deleteCharacter);
  step("deleted");

  // 8. record the new character to the end of a short take, download BVH and USD
  await P(page, (id) => window.__posecast.select(id), created.id);
  await page.click('.tabs button[data-tab="record"]');
  await page.fill("#rec-seconds", "1.5");
  await page.click("#rec-start");
  await until(page, () => document.querySelector("#rec-list li button[data-format=bvh]") !== null, null, 20000);
  const take = await P(page, () => document.querySelector("#rec-list li").dataset.id);
  const [bvh] = await Promise.all([page.waitForEvent("download"), page.click(`#rec-list li[data-id="${take}"] button[data-format=bvh]`)]);
  const bvhPath = join(opts.artifacts, "viewer-download.bvh");
  await bvh.saveAs(bvhPath);
  const [usd] = await Promise.all([page.waitForEvent("download"), page.click(`#rec-list li[data-id="${take}"] button[data-format=usda]`)]);
  const usdPath = join(opts.artifacts, "viewer-download.usda");
  await usd.saveAs(usdPath);
  report.recording = { take, bvh: { path: bvhPath, name: bvh.suggestedFilename() }, usd: { path: usdPath, name: usd.suggestedFilename() } };
  // and one stopped early
  await page.fill("#rec-seconds", "60");
  await page.click("#rec-start");
  await until(page, () => !document.querySelector("#rec-stop").disabled);
  await page.waitForTimeout(1200);
  report.shots.recording = await shot(page, "viewer-recording.png");
  await page.click("#rec-stop");
  await until(page, () => window.__posecast.log.some((e) => e.kind === "record" && /stopped after/.test(e.text)));
  report.recording.stopped = await P(page, () => window.__posecast.log.filter((e) => e.kind === "record").map((e) => e.text));
  step("recorded");

  // 9. a gesture: its block and sync points on the timeline, at the ticks of the feedback
  await P(page, (id) => window.__posecast.select(id), opts.gestureCharacter);
  await page.click('.tabs button[data-tab="character"]');
  await page.click(`#gestures button[data-lexeme="${opts.lexeme}"]`);
  await until(page, () => window.__posecast.log.some((e) => e.kind === "feedback" && / blockProgress web1:end/.test(e.text)), null, 20000);
  await until(page, () => {
    const t = window.__posecast.timeline;
    const b = t.data && t.data.blocks.find((x) => x.block_id === "web1");
    return b && b.ended_tick !== null && t.marks.filter((m) => m.block === "web1" && m.kind === "reached").length >= 3;
  }, null, 10000);
  await page.waitForTimeout(300);
  report.timeline = await P(page, () => {
    const t = window.__posecast.timeline;
    const feedback = window.__posecast.log.filter((e) => e.kind === "feedback" && e.data && e.data.id && e.data.id.startsWith("web1")).map((e) => e.data);
    const check = t.marks.filter((m) => m.block === "web1").map((m) => ({ ...m, xOf: t.xOf(m.tick) }));
    return { block: t.data.blocks.find((b) => b.block_id === "web1"), marks: check, feedback, motion: t.data.motion, now: t.data.now, emotion: t.data.emotion.ticks.length, canvas: t.canvasBox() };
  });
  report.shots.timeline = await shot(page, "viewer-timeline.png");
  step("timeline");

  // 10. the camera: follow the selected character, then reset to the whole crowd
  await page.check("#follow");
  await page.waitForTimeout(2500);
  report.follow = await P(page, (id) => {
    const v = window.__posecast.view;
    const r = window.__posecast.rootOf(id);
    return { target: v.controls.target.toArray(), root: r };
  }, opts.gestureCharacter);
  await page.uncheck("#follow");
  await page.mouse.move(500, 300);
  await page.mouse.wheel(0, -600); // zoom in
  await page.waitForTimeout(800);
  await page.click("#reset-view");
  await page.waitForTimeout(1500);
  report.reset = await layout(page);
  step("camera");
}

async function unreachableScenario(page, context) {
  const origin = new URL(opts.url).origin;
  // the page's own files from disk; everything else goes to a port where nothing listens
  await context.route(`${origin}/**`, (route) => {
    const u = new URL(route.request().url());
    let file = null;
    if (u.pathname === "/") file = join(opts.static, "index.html");
    else if (u.pathname.startsWith("/static/")) file = join(opts.static, u.pathname.slice("/static/".length));
    if (!file || !existsSync(file)) return route.continue();
    const types = { ".html": "text/html", ".js": "text/javascript", ".css": "text/css" };
    return route.fulfill({ status: 200, body: readFileSync(file), contentType: types[extname(file)] || "application/octet-stream" });
  });
  await page.goto(opts.url);
  await until(page, () => window.__posecast && window.__posecast.unreachable && !document.querySelector("#banner").hidden, null, 15000);
  await page.waitForTimeout(1500);
  report.banner = await page.textContent("#banner");
  report.status = await page.textContent("#status");
  report.shots = { unreachable: await shot(page, "viewer-unreachable.png") };
}

/** One line from stdin (the caller's go-ahead). */
function nextLine() {
  return new Promise((resolve) => {
    let buf = "";
    const on = (chunk) => {
      buf += chunk;
      if (buf.includes("\n")) {
        process.stdin.off("data", on);
        process.stdin.pause();
        resolve(buf.trim());
      }
    };
    process.stdin.setEncoding("utf-8");
    process.stdin.on("data", on);
    process.stdin.resume();
  });
}
const tell = (event) => process.stdout.write(JSON.stringify({ event }) + "\n");

async function recoveryScenario(page) {
  await page.goto(opts.url);
  await until(page, () => window.__posecast && window.__posecast.frames >= 10 && window.__posecast.status === "streaming");
  const before = await P(page, () => ({ frames: window.__posecast.frames, selected: window.__posecast.selected }));
  tell("streaming");
  await nextLine();
  await until(page, () => window.__posecast.unreachable && !document.querySelector("#banner").hidden, null, 20000);
  report.down = { banner: await page.textContent("#banner"), status: await page.textContent("#status") };
  report.shots = { down: await shot(page, "viewer-server-down.png") };
  tell("banner");
  await nextLine();
  const frames = await P(page, () => window.__posecast.frames);
  await until(page, (f) => !window.__posecast.unreachable && window.__posecast.status === "streaming" && window.__posecast.frames > f + 10, frames, 60000);
  report.up = {
    banner: await P(page, () => document.querySelector("#banner").hidden),
    status: await page.textContent("#status"),
    selected: await P(page, () => window.__posecast.selected),
    before,
    controlStatus: await P(page, () => window.__posecast.controlStatus),
  };
  report.shots.up = await shot(page, "viewer-server-back.png");
}

async function crowdScenario(page) {
  await page.goto(opts.url);
  await until(page, () => window.__posecast && window.__posecast.frames >= 5 && window.__posecast.rendered >= 3, null, 60000);
  // time spent by the page per frame (JS: level of detail, instancing, labels, WebGL calls)
  const perf = await P(page, async (seconds) => {
    const p = window.__posecast;
    const v = p.view;
    const times = [];
    const render = v.render.bind(v);
    v.render = () => {
      const t = performance.now();
      render();
      times.push(performance.now() - t);
    };
    const r0 = p.rendered, f0 = p.frames, t0 = performance.now();
    await new Promise((r) => setTimeout(r, seconds * 1000));
    const dt = (performance.now() - t0) / 1000;
    v.render = render;
    times.sort((a, b) => a - b);
    return {
      renderFps: (p.rendered - r0) / dt, streamFps: (p.frames - f0) / dt, frames: times.length,
      jsMedianMs: times[Math.floor(times.length / 2)] ?? null, jsP90Ms: times[Math.floor(0.9 * times.length)] ?? null,
      drawCalls: p.drawCalls, lod: p.lod, count: p.characters.length, latencyMs: p.stats.latencyMs,
    };
  }, opts.seconds);
  report.perf = perf;
  report.layout = await layout(page);
  // pick a character drawn as lines (far): a click on it selects it. One whose point the
  // view's own picking gives to it now (a near figure or another far one whose column
  // covers the point would win the click: on a crowd of 1,000 that depends on the framing)
  const far = await P(page, () => {
    const v = window.__posecast.view;
    const pickAt = (at) => {
      let got = null;
      const keep = v.onPick;
      v.onPick = (id) => { got = id; };
      try { v._pick({ clientX: at.x, clientY: at.y }); } finally { v.onPick = keep; }
      return got;
    };
    // the crowd keeps moving (and its level of detail with it) between this choice and the
    // click: take the point whose neighbourhood picks the same character farthest around
    const margin = (id, at) => {
      let m = 0;
      for (const d of [2, 4, 6, 8, 10]) {
        const e = d * Math.SQRT1_2;
        const around = [[-d, 0], [d, 0], [0, -d], [0, d], [-e, -e], [e, e], [-e, e], [e, -e]];
        if (!around.every(([dx, dy]) => pickAt({ x: at.x + dx, y: at.y + dy }) === id)) break;
        m = d;
      }
      return m;
    };
    let first = null, best = null;
    for (let s = 0; s < v.lod.far; s++) {
      const id = v.farIds[s];
      const at = window.__posecast.screenOf(id);
      if (!(at && at.x > 150 && at.x < 900 && at.y > 150 && at.y < 500)) continue;
      first = first || { id, at, margin: -1 };
      if (pickAt(at) !== id) continue;
      const m = margin(id, at);
      if (!best || m > best.margin) best = { id, at, margin: m };
      if (m >= 10) break;
    }
    return best || first;
  });
  if (far) {
    await page.mouse.click(far.at.x, far.at.y);
    await page.waitForTimeout(400);
    report.farPick = { ...far, selected: await P(page, () => window.__posecast.selected) };
  }
  report.shots = { crowd: await shot(page, "viewer-1000.png") };
}

const userDataDir = mkdtempSync(join(tmpdir(), "posecast-chromium-"));
let context;
try {
  context = await chromium.launchPersistentContext(userDataDir, {
    executablePath: opts.executable,
    headless: true,
    args: ARGS,
    viewport: { width: 1400, height: 860 },
    timeout: opts.timeoutMs,
    acceptDownloads: true,
  });
  const page = context.pages()[0] || (await context.newPage());
  page.setDefaultTimeout(opts.timeoutMs);
  page.on("console", (m) => {
    if (m.type() === "error" || m.type() === "warning") report.console.push(`${m.type()}: ${m.text()}`);
  });
  page.on("pageerror", (e) => report.console.push(`pageerror: ${e.message}`));
  report.http = [];
  page.on("response", (r) => {
    if (r.status() >= 400) report.http.push({ status: r.status(), method: r.request().method(), url: r.url(), ms: Date.now() - t0 });
  });
  step("launched", { version: context.browser()?.version() ?? null });
  if (opts.scenario === "keys") await keysScenario(page);
  else if (opts.scenario === "unreachable") await unreachableScenario(page, context);
  else if (opts.scenario === "crowd") await crowdScenario(page);
  else if (opts.scenario === "recovery") await recoveryScenario(page);
  else throw new Error(`unknown scenario ${opts.scenario}`);
  report.ok = true;
} catch (e) {
  report.error = String(e && e.stack ? e.stack : e);
  try {
    const page = context && context.pages()[0];
    if (page) {
      report.failureShot = await shot(page, `viewer-${opts.scenario}-failure.png`);
      report.log = await page.evaluate(() => window.__posecast && window.__posecast.log);
    }
  } catch {}
} finally {
  if (context) await context.close().catch(() => {});
  rmSync(userDataDir, { recursive: true, force: true });
}
process.stdout.write(JSON.stringify(report) + "\n", () => process.exit(report.ok ? 0 : 1));
