// posecast viewer: asks who the key is (keys.js), then wires the stream, the control
// socket, the 3D view, the side panel (character, crowd, recordings) and the timeline.
//
// A key, when the server has keys, is asked for in a dialog (or taken once from
// /?key=KEY and removed from the URL) and kept in sessionStorage for this tab only. When
// the server cannot be reached the page says so in a banner and keeps retrying.
//
// window.__posecast exposes the page's state for tests and for curious users: the
// decoded frame and the joint world positions the page computed and draws, the key's
// scopes, the labels and rings on screen, the timeline's marks, the downloads.

import { ControlSocket, PoseStream } from "./stream.js";
import { CrowdView, NEAR_MAX } from "./scene.js";
import { Panel } from "./panel.js";
import { FaceView } from "./face.js";
import { Access, KeyStore, makeApi, promptForKey } from "./keys.js";
import { CrowdPanel } from "./crowdpanel.js";
import { RecordPanel } from "./recordpanel.js";
import { Timeline } from "./timeline.js";

const params = new URLSearchParams(window.location.search);
const keys = new KeyStore();
keys.adoptFromUrl();
const api = makeApi(keys);
const access = new Access();
const $ = (id) => document.getElementById(id);
const view = new CrowdView($("stage"), $("labels"));
const panel = new Panel($("panel"), access);
const face = new FaceView($("face"));
const log = (kind, text, data) => panel.addLog(kind, text, data);
let stream = null;
let control = null;
let characters = [];
let pending = null;
let rendered = 0;
const renderTimes = [];
let blockCount = 0;
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
const streamTick = () => (stream && stream.last ? Number(stream.last.frame.frameNumber) : null);

const crowd = new CrowdPanel(panel.$("tab-crowd"), {
  api, access, view, log,
  select: (id) => select(id),
  // the deleted character's selection moves to the first of the others
  deleted: (id) => {
    const next = characters.find((c) => c.id !== id);
    if (panel.selected === id && next) select(next.id);
  },
});
const recorder = new RecordPanel(panel.$("tab-record"), { api, access, log, selected: () => panel.selected });
const timeline = new Timeline($("timeline"), { api, access, tick: streamTick });
$("legend-near").textContent = String(NEAR_MAX);

// ---------------------------------------------------------------------- the server's state
const banner = $("banner");
let unreachableSince = null;

function showUnreachable(why) {
  if (unreachableSince === null) unreachableSince = new Date();
  banner.hidden = false;
  banner.dataset.state = "unreachable";
  banner.textContent = `The posecast server at ${window.location.host} cannot be reached ` +
    `since ${unreachableSince.toTimeString().slice(0, 8)} (${why}). The page keeps trying and ` +
    "picks up where it was when the server is back.";
  panel.setStatus("unreachable");
}

function showReachable() {
  if (unreachableSince === null) return false;
  unreachableSince = null;
  banner.hidden = true;
  delete banner.dataset.state;
  return true;
}

/** GET /v1/whoami until it answers, asking for a key while the server refuses the one held. */
async function authenticate() {
  let wait = 500;
  for (;;) {
    try {
      const who = await api("GET", "/v1/whoami");
      showReachable();
      return who;
    } catch (e) {
      if (e.status === 0) {
        showUnreachable(e.cause || e.message);
        await sleep(wait);
        wait = Math.min(5000, wait * 2);
        continue;
      }
      showReachable();
      if (e.status === 401) {
        panel.setStatus("key needed");
        const key = await promptForKey({
          message: "This server needs an API key (ask whoever runs it; scopes: stream to watch, control to gesture and set emotions, admin to manage the crowd).",
          error: keys.key ? `The key was refused: ${e.message}` : "",
        });
        keys.set(key || "");
        continue;
      }
      banner.hidden = false;
      banner.dataset.state = "refused";
      banner.textContent = `The server refuses this page: ${e.code}: ${e.message}`;
      panel.setStatus("refused");
      await sleep(e.status === 429 ? 1000 : 5000);
    }
  }
}

/** Every 2 s: is the server still there? (/v1/health needs no key.) */
function watchHealth() {
  setInterval(async () => {
    try {
      const r = await fetch("/v1/health", { cache: "no-store" });
      if (!r.ok && r.status >= 500) throw new Error(`HTTP ${r.status}`);
      if (showReachable()) {
        log("sent", "the server is reachable again");
        access.set(await authenticate());
      }
    } catch (e) {
      showUnreachable(e.message || String(e));
    }
  }, 2000);
}

async function changeKey() {
  const key = await promptForKey({ message: "Use another API key in this tab (the page reloads with it).", cancellable: true });
  if (key === null) return;
  keys.set(key);
  window.location.reload();
}
panel.onKey = changeKey;

// ---------------------------------------------------------------------- selection
function select(id) {
  const c = characters.find((x) => x.id === id);
  view.select(id);
  panel.select(id, c ? c.name : id, view.emotions.get(id));
  const e = view.emotions.get(id);
  if (e) panel.setEmotion(e[0], e[1]);
  crowd.select(id);
  timeline.select(id, c ? c.name : id);
  access.refresh();
}

async function refreshCharacters() {
  if (!access.allows("stream")) return;
  try {
    const list = await api("GET", "/v1/characters");
    for (const c of list.characters) view.setEmotion(c.id, c.emotion.evaluation, c.emotion.activation);
    // names as the REST API has them: a rename (PATCH) does not reach the stream's table
    const names = new Map(list.characters.map((c) => [c.id, c.name]));
    if (characters.some((c) => names.has(c.id) && names.get(c.id) !== c.name)) {
      characters = characters.map((c) => (names.has(c.id) ? { ...c, name: names.get(c.id) } : c));
      view.setNames(characters);
      panel.setCharacters(characters);
    }
    if (panel.selected) {
      const e = view.emotions.get(panel.selected);
      if (e) panel.setEmotion(e[0], e[1]);
    }
  } catch (e) {
    if (e.status !== 0) console.warn("posecast: characters", e.message);
  }
}

// ---------------------------------------------------------------------- sockets
function startStream() {
  stream = new PoseStream({ key: keys.key, encoding: params.get("encoding") || "q16" });
  stream.addEventListener("status", (e) => {
    if (unreachableSince === null || e.detail === "streaming") panel.setStatus(e.detail);
  });
  stream.addEventListener("schema", (e) => view.setSchema(e.detail));
  stream.addEventListener("characters", (e) => {
    const known = new Map(characters.map((c) => [c.id, c.name]));
    // keep names learnt from the REST API (renames) for characters still there
    characters = e.detail.map((c) => (known.has(c.id) ? { ...c, name: known.get(c.id) } : c));
    view.setNames(characters);
    panel.setCharacters(characters);
    crowd.setCount(characters.length);
    refreshCharacters();
    if (crowd.pendingSelect && characters.some((c) => c.id === crowd.pendingSelect)) {
      select(crowd.pendingSelect);
      crowd.pendingSelect = null;
    } else if ((!panel.selected || !characters.some((c) => c.id === panel.selected)) && characters.length) {
      select(characters[0].id);
    }
  });
  stream.addEventListener("frame", (e) => (pending = e.detail));
  stream.addEventListener("refused", async (e) => {
    log("error", `stream: ${e.detail.code}: ${e.detail.message}`);
    access.set(await authenticate());
    stream.key = keys.key;
    stream.connect();
  });
  stream.connect();
}

function startControl() {
  control = new ControlSocket({ key: keys.key });
  control.addEventListener("refused", (e) => log("error", `control socket: ${e.detail.code}: ${e.detail.message}`));
  control.addEventListener("message", (e) => {
    const m = e.detail;
    if (m.type === "ack") {
      const what = m.of === "bml" ? `block ${m.block} accepted, starts at tick ${m.start_tick ?? m.tick}` : `${m.of} accepted`;
      log("ack", `${m.character || ""}: ${what}`, m);
      for (const w of m.warnings || []) log("warning", `${m.character}: ${w.type || ""} ${w.message || w.description || ""}`, w);
    } else if (m.type === "feedback") {
      const extra = m.warning_type ? ` ${m.warning_type}: ${m.message || ""}` : m.time !== undefined && m.time !== null ? ` t=${Number(m.time).toFixed(2)} s` : "";
      const at = m.tick !== undefined ? ` (tick ${m.tick})` : "";
      log("feedback", `${m.character}: ${m.kind} ${m.id}${extra}${at}`, m);
    } else if (m.type === "warning") {
      log("warning", `${m.character || ""}: ${m.code}: ${m.message}`, m);
    } else if (m.type === "error") {
      log("error", `${m.code}: ${m.message}`, m);
    }
  });
  control.connect();
}

view.onPick = (id) => select(id);
panel.onSelect = (id) => select(id);
panel.onEmotion = async (id, evaluation, activation) => {
  try {
    const r = await api("PUT", `/v1/characters/${encodeURIComponent(id)}/emotion`, { evaluation, activation });
    view.setEmotion(id, r.evaluation, r.activation);
    panel.setEmotion(r.evaluation, r.activation);
    log("emotion", `${id}: emotion set to evaluation ${r.evaluation.toFixed(2)}, activation ${r.activation.toFixed(2)} (tick ${r.tick})`);
  } catch (err) {
    log("error", `${id}: emotion: ${err.message}`);
  }
};
panel.onGesture = (id, lexeme, head) => {
  if (!control) return;
  blockCount += 1;
  const block = { id: `web${blockCount}`, behaviors: [{ type: head ? "head" : "gesture", id: "b1", lexeme }] };
  control.sendBml(id, block);
  log("sent", `${id}: ${block.id} ${head ? "head" : "gesture"} ${lexeme}`);
};
panel.onBml = (id, text) => {
  if (!control) return;
  let bml = text;
  if (!text.startsWith("<")) {
    try {
      bml = JSON.parse(text);
    } catch (err) {
      log("error", `BML is neither XML nor JSON: ${err.message}`);
      return;
    }
  }
  control.sendBml(id, bml);
  log("sent", `${id}: BML block`);
};

// ---------------------------------------------------------------------- the view's tools
$("reset-view").addEventListener("click", () => view.fit());
$("follow").addEventListener("change", (e) => (view.follow = e.target.checked));
$("legend-toggle").addEventListener("click", () => {
  const l = $("legend");
  l.hidden = !l.hidden;
  $("legend-toggle").setAttribute("aria-expanded", String(!l.hidden));
});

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
  timeline.draw();
  rendered += 1;
  const now = performance.now();
  renderTimes.push(now);
  while (renderTimes.length && renderTimes[0] < now - 2000) renderTimes.shift();
  requestAnimationFrame(loop);
}

setInterval(() => {
  const f = stream && stream.last ? stream.last.frame.frameNumber : "–";
  panel.setStats({
    fps: stream ? stream.fps : 0,
    latencyMs: stream ? stream.latencyMs : NaN,
    renderFps: renderTimes.length / 2,
    frame: f,
    count: stream && stream.last ? stream.last.frame.count : characters.length,
  });
  const l = view.lod;
  $("lod").textContent = `${l.near} full · ${l.far} lines · ${l.hidden} out of view`;
}, 250);

window.__posecast = {
  get status() { return stream ? stream.status : "authenticating"; },
  get frames() { return stream ? stream.frames : 0; },
  get rendered() { return rendered; },
  get schema() { return stream ? stream.schema : null; },
  get selected() { return panel.selected; },
  get characters() { return characters; },
  get log() { return panel.log; },
  get stats() {
    return { fps: stream ? stream.fps : 0, latencyMs: stream ? stream.latencyMs : NaN, renderFps: renderTimes.length / 2, rttMs: stream ? 1000 * stream.rtt : NaN };
  },
  get drawCalls() { return view.renderer.info.render.calls; },
  get access() { return { known: access.known, scopes: [...access.scopes], keysRequired: access.keysRequired, principal: access.principal }; },
  get controlStatus() { return control ? control.status : "off"; },
  get lod() { return view.lod; },
  get unreachable() { return unreachableSince !== null; },
  get downloads() { return recorder.downloads; },
  get lastCreated() { return crowd.lastCreated || null; },
  emotion(id) { return view.emotions.get(id) || null; },
  /** The selected character's face as last drawn: {weights: {name: w}, eyes: [4]} or null. */
  get face() { return face.weights ? { weights: face.weights, eyes: face.eyes } : null; },
  /** The newest frame and the world joint positions (N * J * 3, metres) the page drew. */
  snapshot() {
    const last = stream && stream.last;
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
  /** Client-pixel rectangles of the name labels on screen. */
  labels() {
    return [...document.querySelectorAll("#labels .label")]
      .filter((e) => e.style.display !== "none")
      .map((e) => {
        const r = e.getBoundingClientRect();
        return { id: e.dataset.id, left: r.left, top: r.top, right: r.right, bottom: r.bottom };
      });
  },
  ringBoxes: () => view.ringBoxes(),
  stageBox: () => {
    const r = view.renderer.domElement.getBoundingClientRect();
    return { left: r.left, top: r.top, right: r.right, bottom: r.bottom };
  },
  timeline: {
    get data() { return timeline.data; },
    get marks() { return timeline.marks; },
    get fetches() { return timeline.fetches; },
    xOf: (tick) => timeline.xOf(tick),
    canvasBox: () => {
      const r = timeline.canvas.getBoundingClientRect();
      return { left: r.left, top: r.top, right: r.right, bottom: r.bottom };
    },
  },
  select,
  screenOf: (id) => view.screenOf(id),
  screenOfFloor: (x, z) => view.screenOfFloor(x, z),
  rootOf: (id) => view.rootOf(id),
  view,
  get stream() { return stream; },
  get control() { return control; },
};

requestAnimationFrame(loop);
(async () => {
  const who = await authenticate();
  access.set(who);
  panel.setKey(who.principal, who.scopes, who.keys_required);
  watchHealth();
  startStream();
  if (access.allows("control")) startControl();
  else log("warning", `this key has no 'control' scope: gestures, BML and emotions are off (scopes: ${who.scopes.join(", ")})`);
  try {
    panel.setLexicon(await api("GET", "/v1/lexicon"));
  } catch (e) {
    log("error", `lexicon: ${e.message}`);
  }
  await crowd.load();
  await recorder.refresh();
  setInterval(refreshCharacters, 3000);
})();
