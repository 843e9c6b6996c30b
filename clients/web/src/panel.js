// The side panel: the connection and key, live figures, three tabs (the selected
// character: an activation-evaluation disc to click an emotion on, the gesture lexicon as
// buttons, a BML text box; the crowd; recordings, filled by crowdpanel.js and
// recordpanel.js), and the feedback log of the control socket. Controls the key may not
// use are disabled, with a tooltip saying which scope they need (keys.js, Access).

import { emotionColor } from "./scene.js";

const EXAMPLE_BML = `<bml xmlns="http://www.bml-initiative.org/bml/bml-1.0" id="bml1">
  <speech id="s1"><text>Hello there! <sync id="w1"/>Nice to see you.</text></speech>
  <faceLexeme id="f1" lexeme="RAISE_BROWS" amount="0.8" stroke="s1:w1"/>
  <head id="h1" lexeme="NOD" stroke="s1:w1"/>
</bml>`;

// Words placed on the disc (evaluation x, activation y), after Russell's circumplex.
const DISC_WORDS = [
  ["excited", 0.62, 0.62], ["happy", 0.92, 0.18], ["content", 0.72, -0.5],
  ["calm", 0.25, -0.88], ["tired", -0.3, -0.86], ["sad", -0.86, -0.36],
  ["angry", -0.66, 0.62], ["afraid", -0.22, 0.92],
];

const el = (tag, attrs = {}, text = "") => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
};

export class Panel {
  /** @param {HTMLElement} root @param {import("./keys.js").Access} access */
  constructor(root, access) {
    this.root = root;
    this.access = access;
    this.onKey = null;
    this.selected = null;
    this.emotion = [0, 0];
    this.onSelect = null;
    this.onEmotion = null;
    this.onGesture = null;
    this.onBml = null;
    this.log = [];
    root.innerHTML = `
      <header>
        <h1>posecast</h1>
        <a id="docs-link" href="/docs" target="_blank" rel="noopener" title="the REST API, documented (OpenAPI)">API docs</a>
        <button id="key-button" class="small" title="the API key of this tab">key</button>
        <span id="status" class="status">connecting</span>
      </header>
      <dl class="stats">
        <div><dt>stream fps</dt><dd id="fps">–</dd></div>
        <div><dt>latency ms</dt><dd id="latency">–</dd></div>
        <div><dt>render fps</dt><dd id="renderfps">–</dd></div>
        <div><dt>frame</dt><dd id="frame">–</dd></div>
        <div><dt>crowd</dt><dd id="count">–</dd></div>
      </dl>
      <section><h2>Characters</h2><select id="characters" size="4"></select></section>
      <nav class="tabs" role="tablist">
        <button role="tab" data-tab="character" class="active">Character</button>
        <button role="tab" data-tab="crowd">Crowd</button>
        <button role="tab" data-tab="record">Record</button>
      </nav>
      <section id="tab-crowd" class="tab" hidden></section>
      <section id="tab-record" class="tab" hidden></section>
      <section id="selected-section" class="tab tab-character">
        <h2>Selected: <span id="selected-name">none</span></h2>
        <canvas id="face" width="160" height="180" title="the character's face (ARKit blendshapes from the stream)"></canvas>
        <canvas id="disc" width="220" height="220" title="click an emotion"></canvas>
        <div id="emotion-value" class="hint">activation-evaluation disc: click to set the emotion</div>
        <h2>Gestures</h2>
        <div id="gestures" class="buttons"></div>
        <h2>BML</h2>
        <textarea id="bml" spellcheck="false" rows="4"></textarea>
        <button id="send-bml">Send BML</button>
      </section>
      <section class="log-section"><h2>Feedback</h2><ol id="log"></ol></section>`;
    this.$ = (id) => root.querySelector(`#${id}`);
    this.$("bml").value = EXAMPLE_BML;
    for (const b of root.querySelectorAll(".tabs button")) b.addEventListener("click", () => this.showTab(b.dataset.tab));
    this.$("key-button").addEventListener("click", () => this.onKey && this.onKey());
    access.gate(this.$("send-bml"), "control", "sending BML");
    access.gate(this.$("bml"), "control", "sending BML");
    access.addEventListener("change", () => this._gateDisc());
    this.$("characters").addEventListener("change", (e) => this.onSelect && this.onSelect(e.target.value));
    this.$("send-bml").addEventListener("click", () => {
      if (this.selected && this.onBml) this.onBml(this.selected, this.$("bml").value.trim());
    });
    const disc = this.$("disc");
    disc.addEventListener("click", (e) => {
      const r = disc.getBoundingClientRect();
      const x = ((e.clientX - r.left) / r.width) * 2 - 1;
      const y = -(((e.clientY - r.top) / r.height) * 2 - 1);
      const s = Math.max(1, Math.hypot(x / 0.9, y / 0.9));
      const ev = Math.round((x / 0.9 / s) * 1000) / 1000;
      const ac = Math.round((y / 0.9 / s) * 1000) / 1000;
      if (!this.access.allows("control")) return;
      if (this.selected && this.onEmotion) this.onEmotion(this.selected, ev, ac);
    });
    this._gateDisc();
    this.drawDisc();
  }

  showTab(name) {
    for (const b of this.root.querySelectorAll(".tabs button")) b.classList.toggle("active", b.dataset.tab === name);
    this.$("tab-crowd").hidden = name !== "crowd";
    this.$("tab-record").hidden = name !== "record";
    this.$("selected-section").hidden = name !== "character";
  }

  _gateDisc() {
    const why = this.access.reason("control", "setting emotions");
    const disc = this.$("disc");
    disc.classList.toggle("denied", !!why);
    disc.title = why || "click an emotion";
  }

  /** Show the key's name and scopes on the key button. */
  setKey(principal, scopes, keysRequired) {
    const b = this.$("key-button");
    b.textContent = keysRequired ? `key: ${scopes[scopes.length - 1] || "none"}` : "no keys";
    b.title = keysRequired
      ? `${principal}: scopes ${scopes.join(", ")}; click to use another key`
      : "this server checks no API keys (loopback clients may do everything)";
  }

  setStatus(s) {
    const e = this.$("status");
    e.textContent = s;
    e.className = `status ${s === "streaming" ? "ok" : /unreachable|refused/.test(s) ? "err" : "warn"}`;
  }

  setStats({ fps, latencyMs, renderFps, frame, count }) {
    this.$("fps").textContent = fps.toFixed(1);
    this.$("latency").textContent = Number.isFinite(latencyMs) ? latencyMs.toFixed(1) : "–";
    this.$("renderfps").textContent = renderFps.toFixed(0);
    this.$("frame").textContent = String(frame);
    this.$("count").textContent = String(count);
  }

  setCharacters(entries) {
    const sel = this.$("characters");
    const ids = entries.map((c) => `${c.id}\t${c.name}`).join("\n");
    if (sel.dataset.ids === ids) return;
    sel.dataset.ids = ids;
    sel.innerHTML = "";
    for (const c of entries) sel.appendChild(el("option", { value: c.id }, `${c.name} (${c.id})`));
    if (this.selected) sel.value = this.selected;
  }

  select(id, name, emotion) {
    this.selected = id;
    this.emotion = emotion || [0, 0];
    this.$("selected-name").textContent = name ? `${name} (${id})` : id;
    this.$("characters").value = id;
    this.root.classList.add("has-selection");
    this.drawDisc();
  }

  setEmotion(e, a) {
    this.emotion = [e, a];
    this.$("emotion-value").textContent = `evaluation ${e.toFixed(2)}, activation ${a.toFixed(2)}`;
    this.drawDisc();
  }

  setLexicon(lexicon) {
    const box = this.$("gestures");
    box.innerHTML = "";
    const kinds = new Map();
    for (const e of lexicon.entries || []) if (!kinds.has(e.lexeme)) kinds.set(e.lexeme, e.native_mode);
    for (const lexeme of lexicon.lexemes || []) {
      const head = kinds.get(lexeme) === "HEAD";
      const b = el("button", { "data-lexeme": lexeme, class: head ? "head" : "" }, lexeme);
      this.access.gate(b, "control", "gesturing");
      b.addEventListener("click", () => this.selected && this.onGesture && this.onGesture(this.selected, lexeme, head));
      box.appendChild(b);
    }
  }

  addLog(kind, text, data = null) {
    const t = new Date();
    const entry = { time: t.toISOString(), kind, text, data };
    this.log.push(entry);
    const li = el("li", { class: kind }, `${t.toTimeString().slice(0, 8)}  ${text}`);
    const ol = this.$("log");
    ol.appendChild(li);
    while (ol.children.length > 200) ol.removeChild(ol.firstChild);
    ol.scrollTop = ol.scrollHeight;
    return entry;
  }

  /** The disc's coloured background, computed once (48,400 pixels of emotionColor). */
  discBackground(g, w, h, cx, cy, R) {
    if (this._disc) return this._disc;
    const img = g.createImageData(w, h);
    const gamma = (v) => Math.round(255 * Math.pow(v, 1 / 2.2) * 0.8);
    for (let y = 0; y < h; y++) {
      for (let x = 0; x < w; x++) {
        const e = (x - cx) / R, a = -(y - cy) / R;
        if (e * e + a * a > 1) continue;
        const cc = emotionColor(e, a);
        const o = (y * w + x) * 4;
        img.data[o] = gamma(cc.r);
        img.data[o + 1] = gamma(cc.g);
        img.data[o + 2] = gamma(cc.b);
        img.data[o + 3] = 255;
      }
    }
    this._disc = img;
    return img;
  }

  drawDisc() {
    const c = this.$("disc");
    const g = c.getContext("2d");
    const w = c.width, h = c.height, cx = w / 2, cy = h / 2, R = 0.45 * w;
    g.clearRect(0, 0, w, h);
    g.putImageData(this.discBackground(g, w, h, cx, cy, R), 0, 0);
    g.strokeStyle = "rgba(255,255,255,0.55)";
    g.lineWidth = 1;
    g.beginPath();
    g.moveTo(cx - R, cy); g.lineTo(cx + R, cy); g.moveTo(cx, cy - R); g.lineTo(cx, cy + R);
    g.stroke();
    g.beginPath(); g.arc(cx, cy, R, 0, 2 * Math.PI); g.stroke();
    g.fillStyle = "rgba(255,255,255,0.9)";
    g.font = "10px system-ui, sans-serif";
    g.textAlign = "center";
    for (const [word, e, a] of DISC_WORDS) g.fillText(word, cx + e * R * 0.78, cy - a * R * 0.78 + 3);
    g.fillStyle = "rgba(255,255,255,0.6)";
    g.fillText("active", cx, cy - R - 3);
    g.fillText("passive", cx, cy + R + 10);
    g.textAlign = "left"; g.fillText("+", cx + R + 2, cy + 3);
    g.textAlign = "right"; g.fillText("−", cx - R - 2, cy + 3);
    const [e, a] = this.emotion;
    g.beginPath();
    g.arc(cx + e * R, cy - a * R, 6, 0, 2 * Math.PI);
    g.fillStyle = "#fff"; g.fill();
    g.strokeStyle = "#111"; g.lineWidth = 2; g.stroke();
  }
}
