// posecast viewer: wires the stream, the control socket, the 3D view and the panel.
// An API key, when the server has keys, comes from the page URL: /?key=KEY.
//
// window.__posecast exposes the page's state for tests and for curious users: the
// decoded frame and the joint world positions the page computed and draws.

import { ControlSocket, PoseStream } from "./stream.js";
import { CrowdView } from "./scene.js";
import { Panel } from "./panel.js";
import { FaceView } from "./face.js";

const params = new URLSearchParams(window.location.search);
const key = params.get("key") || "";
const headers = key ? { Authorization: `Bearer ${key}` } : {};

async function api(method, path, body) {
  const init = { method, headers: { ...headers } };
  if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  const r = await fetch(path, init);
  const data = r.headers.get("content-type")?.includes("json") ? await r.json() : await r.text();
  if (!r.ok) {
    const err = data && data.error ? `${data.error.code}: ${data.error.message}` : `HTTP ${r.status}`;
    throw new Error(err);
  }
  return data;
}

const stream = new PoseStream({ key, encoding: params.get("encoding") || "q16" });
const control = new ControlSocket({ key });
const view = new CrowdView(document.getElementById("view"), document.getElementById("labels"));
const panel = new Panel(document.getElementById("panel"));
const face = new FaceView(document.getElementById("face"));
let characters = [];
let pending = null;
let rendered = 0;
const renderTimes = [];
let blockCount = 0;

function select(id) {
  const c = characters.find((x) => x.id === id);
  view.select(id);
  panel.select(id, c ? c.name : id, view.emotions.get(id));
  const e = view.emotions.get(id);
  if (e) panel.setEmotion(e[0], e[1]);
}

async function refreshCharacters() {
  try {
    const list = await api("GET", "/v1/characters");
    for (const c of list.characters) view.setEmotion(c.id, c.emotion.evaluation, c.emotion.activation);
    if (panel.selected) {
      const e = view.emotions.get(panel.selected);
      if (e) panel.setEmotion(e[0], e[1]);
    }
  } catch (e) {
    console.warn("posecast: characters", e);
  }
}

stream.addEventListener("status", (e) => panel.setStatus(e.detail));
stream.addEventListener("schema", (e) => view.setSchema(e.detail));
stream.addEventListener("characters", (e) => {
  characters = e.detail;
  view.setNames(characters);
  panel.setCharacters(characters);
  refreshCharacters();
  if (!panel.selected && characters.length) select(characters[0].id);
});
stream.addEventListener("frame", (e) => (pending = e.detail));

view.onPick = (id) => select(id);
panel.onSelect = (id) => select(id);
panel.onEmotion = async (id, evaluation, activation) => {
  try {
    const r = await api("PUT", `/v1/characters/${encodeURIComponent(id)}/emotion`, { evaluation, activation });
    view.setEmotion(id, r.evaluation, r.activation);
    panel.setEmotion(r.evaluation, r.activation);
    panel.addLog("emotion", `${id}: emotion set to evaluation ${r.evaluation.toFixed(2)}, activation ${r.activation.toFixed(2)} (tick ${r.tick})`);
  } catch (err) {
    panel.addLog("error", `${id}: emotion: ${err.message}`);
  }
};
panel.onGesture = (id, lexeme, head) => {
  blockCount += 1;
  const block = { id: `web${blockCount}`, behaviors: [{ type: head ? "head" : "gesture", id: "b1", lexeme }] };
  control.sendBml(id, block);
  panel.addLog("sent", `${id}: ${block.id} ${head ? "head" : "gesture"} ${lexeme}`);
};
panel.onBml = (id, text) => {
  let bml = text;
  if (!text.startsWith("<")) {
    try {
      bml = JSON.parse(text);
    } catch (err) {
      panel.addLog("error", `BML is neither XML nor JSON: ${err.message}`);
      return;
    }
  }
  control.sendBml(id, bml);
  panel.addLog("sent", `${id}: BML block`);
};
control.addEventListener("message", (e) => {
  const m = e.detail;
  if (m.type === "ack") {
    const what = m.of === "bml" ? `block ${m.block} accepted, starts at tick ${m.start_tick ?? m.tick}` : `${m.of} accepted`;
    panel.addLog("ack", `${m.character || ""}: ${what}`);
    for (const w of m.warnings || []) panel.addLog("warning", `${m.character}: ${w.type || ""} ${w.message || w.description || ""}`);
  } else if (m.type === "feedback") {
    const extra = m.warning_type ? ` ${m.warning_type}: ${m.message || ""}` : m.time !== undefined && m.time !== null ? ` t=${Number(m.time).toFixed(2)} s` : "";
    panel.addLog("feedback", `${m.character}: ${m.kind} ${m.id}${extra}`);
  } else if (m.type === "warning") {
    panel.addLog("warning", `${m.character || ""}: ${m.code}: ${m.message}`);
  } else if (m.type === "error") {
    panel.addLog("error", `${m.code}: ${m.message}`);
  }
});

async function loadLexicon() {
  try {
    panel.setLexicon(await api("GET", "/v1/lexicon"));
  } catch (e) {
    panel.addLog("error", `lexicon: ${e.message}`);
  }
}

function drawFace(last) {
  const f = last.frame;
  const row = panel.selected ? last.ids.indexOf(panel.selected) : -1;
  if (row < 0 || !f.faceWeights) return;
  const n = 52;
  face.draw(f.faceWeights.subarray(row * n, row * n + n), f.eyes.subarray(row * 4, row * 4 + 4));
}

function loop() {
  if (pending) {
    view.update(pending.frame, pending.ids, pending.positions);
    drawFace(pending);
    pending = null;
  }
  view.render();
  rendered += 1;
  const now = performance.now();
  renderTimes.push(now);
  while (renderTimes.length && renderTimes[0] < now - 2000) renderTimes.shift();
  requestAnimationFrame(loop);
}

setInterval(() => {
  const f = stream.last ? stream.last.frame.frameNumber : "–";
  panel.setStats({
    fps: stream.fps,
    latencyMs: stream.latencyMs,
    renderFps: renderTimes.length / 2,
    frame: f,
    count: stream.last ? stream.last.frame.count : characters.length,
  });
}, 250);
setInterval(refreshCharacters, 3000);

window.__posecast = {
  get status() { return stream.status; },
  get frames() { return stream.frames; },
  get rendered() { return rendered; },
  get schema() { return stream.schema; },
  get selected() { return panel.selected; },
  get characters() { return characters; },
  get log() { return panel.log; },
  get stats() {
    return { fps: stream.fps, latencyMs: stream.latencyMs, renderFps: renderTimes.length / 2, rttMs: 1000 * stream.rtt };
  },
  get drawCalls() { return view.renderer.info.render.calls; },
  emotion(id) { return view.emotions.get(id) || null; },
  /** The selected character's face as last drawn: {weights: {name: w}, eyes: [4]} or null. */
  get face() { return face.weights ? { weights: face.weights, eyes: face.eyes } : null; },
  /** The newest frame and the world joint positions (N * J * 3, metres) the page drew. */
  snapshot() {
    const last = stream.last;
    if (!last) return null;
    const f = last.frame;
    return {
      frameNumber: Number(f.frameNumber),
      timestamp: f.timestamp,
      encoding: f.encoding,
      ids: last.ids,
      joints: f.joints,
      rootPositions: Array.from(f.rootPositions),
      rotations: Array.from(f.rotations),
      positions: Array.from(last.positions),
    };
  },
  select,
  screenOf: (id) => view.screenOf(id),
  view,
  stream,
  control,
};

stream.connect();
control.connect();
loadLexicon();
requestAnimationFrame(loop);
