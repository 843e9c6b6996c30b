// The timeline of the selected character, scrolling with the stream: what its motion
// program did over the last minute and does now, from GET /v1/characters/{id}/timeline
// (polled twice a second; the page guesses nothing).
//
// Lanes, oldest left, now at the right edge less a few seconds of future:
//   motion   rests (grey, with the resting posture: weight on the left foot, right, both),
//            balance shifts (blue, from -> to posture, the clip), supplemental idles
//            (violet, the clip); the next decision as a dashed line;
//   BML      each block as a bar (start to end, or to its predicted end while running)
//            and a row per behaviour with its sync points: predicted (hollow triangle, at
//            the tick the realizer planned) and reached (filled dot, at the tick its
//            syncPointProgress came);
//   emotion  evaluation (yellow) and activation (red) in [-1, 1].
// Hovering shows what is under the pointer.

const MAX_PAST = 60; // seconds shown before now, at most (the wheel zooms: 10 to 60 s)
const FUTURE = 6; // seconds shown after now
const LANE = { axis: 16, motion: 30, row: 17, emotion: 54 };
const COLORS = {
  rest: "#59626d", shift: "#4f86c6", supplemental: "#9a7fc4", block: "#3f6e57",
  blockRunning: "#4f9a73", predicted: "#e8e8e8", reached: "#ffb347", evaluation: "#e8c547",
  activation: "#ef6b6b", now: "#ffffff", text: "#dde3ea", dim: "#8d98a5", grid: "#2c333b",
};
const POSTURE = { left: "L", right: "R", both: "both", none: "?" };

export class Timeline {
  /**
   * @param {HTMLElement} root
   * @param {{api: Function, access: import("./keys.js").Access, tick: () => number | null}} ctx
   */
  constructor(root, ctx) {
    this.root = root;
    this.ctx = ctx;
    this.character = null;
    this.name = "";
    this.data = null;
    this.marks = [];
    this.items = [];
    this.fetches = 0;
    root.innerHTML = `
      <div class="tl-head"><span id="tl-title">Timeline</span><span id="tl-now" class="dim"></span></div>
      <canvas id="tl-canvas"></canvas>
      <div id="tl-tip" class="tl-tip" hidden></div>`;
    this.canvas = root.querySelector("#tl-canvas");
    this.tip = root.querySelector("#tl-tip");
    this.canvas.addEventListener("mousemove", (e) => this._hover(e));
    this.canvas.addEventListener("mouseleave", () => (this.tip.hidden = true));
    this.past = MAX_PAST;
    this.canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.past = Math.max(10, Math.min(MAX_PAST, this.past * (e.deltaY > 0 ? 1.25 : 0.8)));
      this._drawn = null;
    }, { passive: false });
    this.canvas.title = "wheel: zoom in time";
    this._timer = setInterval(() => this.fetch(), 500);
  }

  select(id, name) {
    if (id !== this.character) this.data = null;
    this.character = id;
    this.name = name || id;
    this.root.querySelector("#tl-title").textContent = id ? `Timeline · ${this.name} (${id})` : "Timeline";
    this.fetch();
  }

  async fetch() {
    const id = this.character;
    if (!id || this._busy || !this.ctx.access.allows("stream")) return;
    this._busy = true;
    try {
      const d = await this.ctx.api("GET", `/v1/characters/${encodeURIComponent(id)}/timeline`);
      if (id === this.character) {
        this.data = d;
        this.fetches += 1;
        this._describeNow();
      }
    } catch (e) {
      if (id === this.character) this.root.querySelector("#tl-now").textContent = ` · ${e.message}`;
      if (e.status === 404 && id === this.character) this.character = null; // it is gone
    } finally {
      this._busy = false;
    }
  }

  _describeNow() {
    const d = this.data;
    const n = d && d.now;
    if (!n) return;
    const left = Math.max(0, (n.next_decision_tick - d.tick) / d.tick_rate);
    const what = n.phase === "rest"
      ? `resting, weight on ${n.posture === "both" ? "both feet" : `the ${n.posture} foot`}`
      : n.phase === "shift" ? `balance shift from ${n.posture} (${n.clip_name || n.clip})` : `supplemental idle (${n.clip_name || n.clip})`;
    const running = d.blocks.filter((b) => b.started_tick !== null && b.ended_tick === null).map((b) => b.block_id);
    this.root.querySelector("#tl-now").textContent =
      ` · now: ${what}; next decision in ${left.toFixed(1)} s${running.length ? `; BML running: ${running.join(", ")}` : ""}`;
  }

  /** x (CSS pixels in the canvas) of a tick, given the tick now. */
  xOf(tick, now = this._now) {
    const rate = this.data ? this.data.tick_rate : 30;
    const w = this._w || 1;
    const x0 = this._x0 || 0;
    return x0 + ((tick - (now - this.past * rate)) / ((this.past + FUTURE) * rate)) * (w - x0);
  }

  /** Redraw (each animation frame; cheap when nothing changed). */
  draw() {
    const d = this.data;
    const c = this.canvas;
    const w = c.clientWidth, h = c.clientHeight;
    if (!w || !h) return;
    const streamTick = this.ctx.tick();
    // the stream's tick; the server's when the stream lags behind what it already told
    const now = Math.max(streamTick ?? 0, d ? d.tick : 0);
    const key = `${now}|${w}|${h}|${this.fetches}|${this.character}`;
    if (key === this._drawn) return;
    this._drawn = key;
    const dpr = window.devicePixelRatio || 1;
    if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
      c.width = Math.round(w * dpr);
      c.height = Math.round(h * dpr);
    }
    const g = c.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, w, h);
    this._w = w;
    this._x0 = 64;
    this._now = now;
    this.marks = [];
    this.items = [];
    g.font = "10px system-ui, sans-serif";
    g.textBaseline = "middle";
    if (!d) {
      g.fillStyle = COLORS.dim;
      g.fillText(this.character ? "waiting for the timeline…" : "select a character", 70, h / 2);
      return;
    }
    const rate = d.tick_rate;
    const x = (t) => this.xOf(t, now);
    const x0 = this._x0;
    // axis: a line every 10 s back from now
    g.strokeStyle = COLORS.grid;
    g.fillStyle = COLORS.dim;
    g.lineWidth = 1;
    const step = this.past > 30 ? 10 : this.past > 15 ? 5 : 2;
    for (let s = -Math.floor(this.past / step) * step; s <= FUTURE; s += step) {
      const xs = x(now + s * rate);
      g.beginPath(); g.moveTo(xs, LANE.axis); g.lineTo(xs, h); g.stroke();
      g.textAlign = "center";
      g.fillText(s === 0 ? "now" : `${s} s`, xs, 8);
    }
    g.textAlign = "left";
    let y = LANE.axis + 2;
    const laneLabel = (text, top, height) => {
      g.fillStyle = COLORS.dim;
      g.fillText(text, 4, top + height / 2);
    };
    const clipX = (v) => Math.max(x0, Math.min(w, v));

    // motion lane
    laneLabel("motion", y, LANE.motion);
    const motion = d.motion;
    for (let i = 0; i < motion.length; i++) {
      const m = motion[i];
      // the last one lasts until its next decision, or until now if the page has not heard
      // of that decision yet
      const end = i + 1 < motion.length ? motion[i + 1].tick : Math.max(d.now ? d.now.next_decision_tick : d.tick, now);
      const a = clipX(x(m.tick)), b = clipX(x(end));
      if (b <= x0 || a >= w) continue;
      g.fillStyle = COLORS[m.kind] || COLORS.rest;
      const top = y + (m.kind === "rest" ? 8 : 3), hh = m.kind === "rest" ? LANE.motion - 16 : LANE.motion - 6;
      g.fillRect(a, top, Math.max(1, b - a - 1), hh);
      const text = m.kind === "rest" ? `rest ${POSTURE[m.to] || m.to}`
        : m.kind === "shift" ? `${POSTURE[m.from]}→${POSTURE[m.to]}` : shortClip(m.clip_name);
      if (b - a > 28) {
        g.save(); g.beginPath(); g.rect(a, y, b - a - 2, LANE.motion); g.clip();
        g.fillStyle = COLORS.text; g.fillText(text, a + 3, y + LANE.motion / 2); g.restore();
      }
      this.items.push({ l: a, r: b, t: y, b: y + LANE.motion, text: describeDecision(m, end, rate) });
    }
    if (d.now) {
      const xn = x(d.now.next_decision_tick);
      g.setLineDash([3, 3]); g.strokeStyle = COLORS.text;
      g.beginPath(); g.moveTo(xn, y); g.lineTo(xn, y + LANE.motion); g.stroke(); g.setLineDash([]);
      this.items.push({ l: xn - 3, r: xn + 3, t: y, b: y + LANE.motion, text: `next decision at tick ${d.now.next_decision_tick}` });
    }
    y += LANE.motion + 4;

    // BML lane: a block bar, then one row per behaviour
    const blocks = d.blocks;
    const rowsTop = y;
    laneLabel("BML", y, LANE.row);
    if (!blocks.length) {
      g.fillStyle = COLORS.dim;
      g.fillText("no BML in the last minute", x0 + 4, y + LANE.row / 2);
    }
    // stack blocks that overlap in time into separate rows
    const ends = [];
    const maxRows = Math.max(1, Math.floor((h - LANE.emotion - rowsTop - 4) / LANE.row));
    for (const blk of blocks) {
      const start = blk.started_tick ?? blk.start_tick;
      const end = blk.ended_tick ?? blk.predicted_end_tick ?? d.tick;
      const rowsNeeded = 1 + blk.behaviors.length;
      let r = 0;
      while (r < ends.length && ends[r] > start) r += 1;
      for (let k = 0; k < rowsNeeded; k++) ends[r + k] = Math.max(ends[r + k] || 0, end + 1);
      if (r + rowsNeeded > maxRows) continue;
      const top = rowsTop + r * LANE.row;
      const a = clipX(x(start)), b = clipX(x(end));
      if (b > x0 && a < w) {
        g.fillStyle = blk.ended_tick === null ? COLORS.blockRunning : COLORS.block;
        g.fillRect(a, top + 2, Math.max(2, b - a), LANE.row - 4);
        g.fillStyle = COLORS.text;
        g.save(); g.beginPath(); g.rect(a, top, Math.max(0, b - a), LANE.row); g.clip();
        const whats = blk.behaviors.map((x) => x.what).filter(Boolean).join(", ");
        g.fillText(`${blk.block_id}${whats ? " " + whats : ""}${blk.interrupted ? " (interrupted)" : ""}`, a + 3, top + LANE.row / 2); g.restore();
        this.items.push({ l: a, r: b, t: top, b: top + LANE.row, text: describeBlock(blk) });
      }
      blk.behaviors.forEach((beh, k) => {
        const rowTop = top + (k + 1) * LANE.row, mid = rowTop + LANE.row / 2;
        g.strokeStyle = COLORS.grid;
        g.beginPath(); g.moveTo(a, mid); g.lineTo(b, mid); g.stroke();
        for (const sp of beh.sync_points) {
          if (sp.predicted_tick !== null) {
            const xp = x(sp.predicted_tick);
            if (xp >= x0 && xp <= w) {
              g.strokeStyle = COLORS.predicted; g.lineWidth = 1;
              g.beginPath(); g.moveTo(xp - 4, rowTop + 2); g.lineTo(xp + 4, rowTop + 2); g.lineTo(xp, rowTop + 8); g.closePath(); g.stroke();
              this._mark(blk, beh, sp, "predicted", sp.predicted_tick, xp, rowTop + 5);
            }
          }
          if (sp.reached_tick !== null) {
            const xr = x(sp.reached_tick);
            if (xr >= x0 && xr <= w) {
              g.fillStyle = COLORS.reached;
              g.beginPath(); g.arc(xr, mid + 3, 3, 0, 2 * Math.PI); g.fill();
              this._mark(blk, beh, sp, "reached", sp.reached_tick, xr, mid + 3);
            }
          }
        }
        if (b - a > 40) {
          g.fillStyle = COLORS.dim;
          g.fillText(`${beh.id} ${beh.type || ""} ${beh.what || ""}`, Math.max(x0, a) + 2, rowTop + 4);
        }
      });
    }

    // emotion lane
    const ey = h - LANE.emotion - 2;
    laneLabel("emotion", ey, LANE.emotion);
    const e = d.emotion;
    const yv = (v) => ey + LANE.emotion / 2 - (v * (LANE.emotion - 6)) / 2;
    g.strokeStyle = COLORS.grid;
    g.beginPath(); g.moveTo(x0, yv(0)); g.lineTo(w, yv(0)); g.stroke();
    for (const [key, color] of [["evaluation", COLORS.evaluation], ["activation", COLORS.activation]]) {
      g.strokeStyle = color; g.lineWidth = 1.5;
      g.beginPath();
      let started = false;
      e.ticks.forEach((t, i) => {
        const xt = x(t);
        if (xt < x0) return;
        if (!started) { g.moveTo(xt, yv(e[key][i])); started = true; } else g.lineTo(xt, yv(e[key][i]));
      });
      g.stroke();
    }
    g.lineWidth = 1;
    const last = e.ticks.length - 1;
    if (last >= 0) {
      g.fillStyle = COLORS.evaluation; g.fillText(`evaluation ${e.evaluation[last].toFixed(2)}`, x0 + 4, ey + 7);
      g.fillStyle = COLORS.activation; g.fillText(`activation ${e.activation[last].toFixed(2)}`, x0 + 104, ey + 7);
      this.items.push({ l: x0, r: w, t: ey, b: ey + LANE.emotion, text: `emotion now: evaluation ${e.evaluation[last].toFixed(2)}, activation ${e.activation[last].toFixed(2)} (sampled every ${e.every_ticks} ticks)` });
    }
    // now
    const xnow = x(now);
    g.strokeStyle = COLORS.now; g.globalAlpha = 0.6;
    g.beginPath(); g.moveTo(xnow, LANE.axis); g.lineTo(xnow, h); g.stroke();
    g.globalAlpha = 1;
  }

  _mark(blk, beh, sp, kind, tick, x, y) {
    this.marks.push({ block: blk.block_id, behavior: beh.id, sync: sp.name, kind, tick, x, y });
    const other = kind === "predicted" ? sp.reached_tick : sp.predicted_tick;
    const text = `${blk.block_id}:${beh.id}:${sp.name} ${kind} at tick ${tick}` +
      (kind === "predicted" ? ` (${sp.predicted_time.toFixed(3)} s after the start)` : ` (${sp.reached_time.toFixed(3)} s)`) +
      (other !== null ? `; ${kind === "predicted" ? "reached" : "predicted"} at ${other}` : "");
    this.items.unshift({ l: x - 4, r: x + 4, t: y - 5, b: y + 5, text });
  }

  _hover(e) {
    const r = this.canvas.getBoundingClientRect();
    const px = e.clientX - r.left, py = e.clientY - r.top;
    const it = this.items.find((i) => px >= i.l && px <= i.r && py >= i.t && py <= i.b);
    this.tip.hidden = !it;
    if (!it) return;
    this.tip.textContent = it.text;
    this.tip.style.left = `${Math.min(px + 12, r.width - 260)}px`;
    this.tip.style.top = `${Math.max(0, py - 30)}px`;
  }
}

function shortClip(name) {
  if (!name) return "";
  const parts = name.split("/");
  return parts.length > 1 ? parts.slice(0, 2).join("/") : name;
}

function describeDecision(m, end, rate) {
  const secs = ((end - m.tick) / rate).toFixed(1);
  const emo = `emotion ${m.emotion.evaluation.toFixed(2)}, ${m.emotion.activation.toFixed(2)}`;
  if (m.kind === "rest") return `tick ${m.tick}: rest on ${m.to} for ${secs} s (${emo})`;
  const what = m.kind === "shift" ? `balance shift ${m.from} → ${m.to}` : "supplemental idle";
  return `tick ${m.tick}: ${what}, clip ${m.clip_name || m.clip}, ${secs} s (${emo}${m.matched ? "" : "; no clip for this emotion: neutral"})`;
}

function describeBlock(b) {
  const beh = b.behaviors.map((x) => `${x.id} ${x.type || ""}${x.what ? " " + x.what : ""}`).join(", ");
  const end = b.ended_tick !== null ? `ended at ${b.ended_tick}${b.interrupted ? " (interrupted)" : ""}` : `predicted end ${b.predicted_end_tick}`;
  const warn = b.warnings.length ? `; warnings: ${b.warnings.map((w) => w.type).join(", ")}` : "";
  return `block ${b.block_id}: starts ${b.started_tick ?? b.start_tick}, ${end}; ${beh}${warn}`;
}
