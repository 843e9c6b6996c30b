// Drive the viewer in headless Chromium (Debian's /usr/bin/chromium through playwright-core)
// and report what the page did, as one JSON object on stdout. Run by
// tests/test_viewer_browser.py against a real `posecast serve`; usable by hand too:
//
//   node clients/web/e2e/viewer.mjs '{"url": "http://127.0.0.1:8765/", "screenshot": "viewer.png"}'
//
// Options (JSON, argv[2]): url; screenshot (PNG path); character (to click and gesture,
// default the third of the table); lexeme ("wave"); bvh (URL of a BVH file to load with
// three.js's BVHLoader); bvhFrames (frame indices to report); executable
// ("/usr/bin/chromium"); timeoutMs (30000).
import { mkdtempSync, rmSync, writeFileSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { chromium } from "playwright-core";

const opts = { lexeme: "wave", executable: "/usr/bin/chromium", timeoutMs: 30000, bvhFrames: [0], ...JSON.parse(process.argv[2] || "{}") };
const ARGS = [
  "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
  "--disable-background-networking", "--disable-component-update", "--disable-sync",
  "--no-first-run", "--disable-quic", "--disable-dev-shm-usage",
];
const report = { ok: false, console: [], steps: {} };
const t0 = Date.now();
const step = (name, value) => {
  report.steps[name] = { ms: Date.now() - t0, ...value };
};

const userDataDir = mkdtempSync(join(tmpdir(), "posecast-chromium-"));
let context;
try {
  context = await chromium.launchPersistentContext(userDataDir, {
    executablePath: opts.executable,
    headless: true,
    args: ARGS,
    viewport: { width: 1400, height: 820 },
    timeout: opts.timeoutMs,
  });
  const page = context.pages()[0] || (await context.newPage());
  page.setDefaultTimeout(opts.timeoutMs);
  page.on("console", (m) => {
    if (m.type() === "error" || m.type() === "warning") report.console.push(`${m.type()}: ${m.text()}`);
  });
  page.on("pageerror", (e) => report.console.push(`pageerror: ${e.message}`));
  step("launched", { version: context.browser()?.version() ?? null });

  await page.goto(opts.url);
  await page.waitForFunction(() => window.__posecast && window.__posecast.frames >= 20 && window.__posecast.rendered >= 3, null, { polling: 100 });
  step("streaming", await page.evaluate(() => ({
    status: window.__posecast.status,
    frames: window.__posecast.frames,
    drawCalls: window.__posecast.drawCalls,
    webgl: !!document.querySelector("#view canvas").getContext("webgl2"),
  })));

  // the page's own world positions of a few frames, for the test to check against the server
  const snapshots = [];
  for (let i = 0; i < 3; i++) {
    snapshots.push(await page.evaluate(() => window.__posecast.snapshot()));
    await page.waitForTimeout(150);
  }
  report.snapshots = snapshots;

  // click a character in the 3D view
  const ids = snapshots[0].ids;
  const target = opts.character || ids[Math.min(2, ids.length - 1)];
  const at = await page.evaluate((id) => window.__posecast.screenOf(id), target);
  await page.mouse.click(at.x, at.y);
  await page.waitForFunction((id) => window.__posecast.selected === id, target, { timeout: 5000, polling: 100 });
  step("picked", { target, at, selected: await page.evaluate(() => window.__posecast.selected) });

  // an emotion from the disc (evaluation 0.7, activation 0.5): PUT over REST, logged
  const disc = await page.locator("#disc").boundingBox();
  await page.mouse.click(disc.x + disc.width * (0.5 + 0.45 * 0.7), disc.y + disc.height * (0.5 - 0.45 * 0.5));
  await page.waitForFunction(() => window.__posecast.log.some((e) => e.kind === "emotion"), null, { timeout: 10000, polling: 100 });
  step("emotion", {});
  // a gesture button: its ack and feedback (control socket) appear in the log
  await page.click(`#gestures button[data-lexeme="${opts.lexeme}"]`);
  await page.waitForFunction(() => window.__posecast.log.some((e) => e.kind === "feedback" && /:b1:ready /.test(e.text)), null, { timeout: 10000, polling: 100 });
  if (opts.screenshot) await page.screenshot({ path: opts.screenshot });
  step("screenshot", { path: opts.screenshot || null });
  await page.waitForFunction(() => window.__posecast.log.some((e) => e.kind === "feedback" && / blockProgress \S+:end/.test(e.text)), null, { timeout: 15000, polling: 100 });
  // the BML box's example (speech with a mark, a faceLexeme on it): the drawn face moves
  await page.evaluate(() => {
    // sampled in the page (a round trip to the driver takes longer than a frame)
    window.__faceSamples = [];
    const t0 = performance.now();
    window.__faceTimer = setInterval(() => {
      const f = window.__posecast.face;
      if (f) window.__faceSamples.push({ t: performance.now() - t0, jawOpen: f.weights.jawOpen, brow: f.weights.browOuterUpLeft, blink: f.weights.eyeBlinkLeft });
    }, 25);
  });
  await page.click("#send-bml");
  await page.waitForTimeout(3500);
  const faces = await page.evaluate(() => { clearInterval(window.__faceTimer); return window.__faceSamples; });
  report.faces = faces;
  if (opts.faceShot) {
    // a lasting smile and a long vowel, then the drawn face while the mouth is open
    await page.evaluate((id) => window.__posecast.control.sendBml(id, { id: "webface", behaviors: [
      { type: "faceShift", id: "f1", lexeme: "SMILE", amount: 1.0 },
      { type: "speech", id: "s1", "posecast:visemes": [{ time: 0, viseme: "sil" }, { time: 0.2, viseme: "aa" }, { time: 6.0, viseme: "sil" }], text: "Aaaaah" }] }), target);
    await page.waitForFunction(() => { const f = window.__posecast.face; return f && f.weights.jawOpen > 0.3 && f.weights.mouthSmileLeft > 0.4; }, null, { timeout: 10000, polling: 40 });
    // the canvas's own pixels, as drawn with these weights
    const shot = await page.evaluate(() => ({ face: window.__posecast.face, png: document.getElementById("face").toDataURL("image/png") }));
    report.faceAtShot = shot.face;
    writeFileSync(opts.faceShot, Buffer.from(shot.png.split(",")[1], "base64"));
    report.faceShot = opts.faceShot;
  }
  step("face", { samples: faces.length });
  report.log = await page.evaluate(() => window.__posecast.log);
  report.emotion = await page.evaluate((id) => window.__posecast.emotion(id), target);
  report.stats = await page.evaluate(() => window.__posecast.stats);
  step("gestured", { lines: report.log.length });

  if (opts.bvh) {
    report.bvh = await page.evaluate(async ({ url, frames }) => {
      const THREE = await import("three");
      const { BVHLoader } = await import("three/addons/loaders/BVHLoader.js");
      const text = await (await fetch(url)).text();
      const result = new BVHLoader().parse(text);
      const bones = result.skeleton.bones;
      const root = bones[0];
      const mixer = new THREE.AnimationMixer(root);
      const action = mixer.clipAction(result.clip);
      action.setLoop(THREE.LoopOnce, 1); // the last keyframe must not wrap to the first
      action.clampWhenFinished = true;
      action.play();
      const times = result.clip.tracks[0].times;
      const out = [];
      const v = new THREE.Vector3();
      for (const f of frames) {
        mixer.setTime(times[f]);
        root.updateMatrixWorld(true);
        out.push(bones.filter((b) => b.name !== "ENDSITE").map((b) => b.getWorldPosition(v).toArray()));
      }
      return { names: bones.filter((b) => b.name !== "ENDSITE").map((b) => b.name), frames, keyframes: times.length, positions: out };
    }, { url: opts.bvh, frames: opts.bvhFrames });
    step("bvh", { joints: report.bvh.names.length, keyframes: report.bvh.keyframes });
  }
  report.ok = true;
} catch (e) {
  report.error = String(e && e.stack ? e.stack : e);
} finally {
  if (context) await context.close().catch(() => {});
  rmSync(userDataDir, { recursive: true, force: true });
}
// exit only once the report is flushed: a pipe takes it in chunks
process.stdout.write(JSON.stringify(report) + "\n", () => process.exit(report.ok ? 0 : 1));
