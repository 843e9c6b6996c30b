// The viewer's two sockets: the pose stream (/v1/stream) and the control socket
// (/v1/control), both speaking protocol/SPEC.md through codec.js.
//
// PoseStream keeps the schema and the character table, subscribes to every character
// (q16 by default), decodes each frame and computes joint world positions with the codec's
// forward kinematics. It measures the frame rate (frames received per second) and the
// latency from a tick's server timestamp to its receipt, with the server clock estimated
// from ping/pong round trips (offset = server_time - midpoint of the round trip), so the
// figure is right even when the page runs on another machine.

import { decodeMessage, encodeClientMessage, forwardKinematics } from "./codec.js";

/** ws:// or wss:// URL of an endpoint of the server that served the page. */
export function socketUrl(path, key) {
  const u = new URL(path, window.location.href);
  u.protocol = u.protocol === "https:" ? "wss:" : "ws:";
  if (key) u.searchParams.set("key", key);
  return u.toString();
}

/** A sliding window of (time, value) samples, for rates and medians. */
class Window {
  constructor(seconds) {
    this.seconds = seconds;
    this.t = [];
    this.v = [];
  }
  push(t, v) {
    this.t.push(t);
    this.v.push(v);
    while (this.t.length && this.t[0] < t - this.seconds) {
      this.t.shift();
      this.v.shift();
    }
  }
  rate(now) {
    const n = this.t.filter((x) => x >= now - this.seconds).length;
    return n / this.seconds;
  }
  quantile(q) {
    if (!this.v.length) return NaN;
    const s = [...this.v].sort((a, b) => a - b);
    return s[Math.min(s.length - 1, Math.floor(q * s.length))];
  }
}

export class PoseStream extends EventTarget {
  /**
   * @param {{key?: string, encoding?: "q16" | "f32"}} [options]
   */
  constructor(options = {}) {
    super();
    this.key = options.key || "";
    this.encoding = options.encoding || "q16";
    this.hello = null;
    this.schema = null;
    /** @type {Map<number, {index: number, id: string, name: string}>} */
    this.table = new Map();
    this.tableVersion = null;
    this.frames = 0;
    this.last = null; // {frame, ids, positions}
    this.offset = 0; // server clock - Date.now()/1000, seconds
    this.rtt = NaN;
    this.status = "connecting";
    this._arrivals = new Window(2.0);
    this._latency = new Window(2.0);
    this._pings = new Map();
    this._pingId = 0;
    this._timer = null;
    this._retry = 500;
  }

  connect() {
    const ws = new WebSocket(socketUrl("/v1/stream", this.key));
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    this.refusal = null;
    this._opened = false;
    this._setStatus("connecting");
    ws.onmessage = (ev) => this._onMessage(ev.data);
    ws.onclose = (ev) => {
      clearInterval(this._timer);
      if (this._stopped) return;
      if (this.refusal) {
        // a key the server does not take: retrying would only be refused again
        this._setStatus(`refused: ${this.refusal.code}`);
        this.dispatchEvent(new CustomEvent("refused", { detail: this.refusal }));
        return;
      }
      const wait = this._retry;
      this._setStatus(this._opened ? `closed (${ev.code}${ev.reason ? " " + ev.reason : ""})` : `unreachable (retry in ${(wait / 1000).toFixed(1)} s)`);
      this._reconnect = setTimeout(() => this.connect(), wait);
      this._retry = Math.min(8000, this._retry * 2);
    };
    ws.onopen = () => {
      this._opened = true;
      this._retry = 500;
      this._timer = setInterval(() => this.ping(), 2000);
    };
  }

  /** Close for good (no reconnection). */
  stop() {
    this._stopped = true;
    clearTimeout(this._reconnect);
    clearInterval(this._timer);
    if (this.ws) this.ws.close();
  }

  ping() {
    if (!this.ws || this.ws.readyState !== WebSocket.OPEN) return;
    const id = ++this._pingId;
    const t = Date.now() / 1000;
    this._pings.set(id, t);
    this.ws.send(encodeClientMessage({ type: "ping", id, client_time: t }));
  }

  /** Frames received per second over the last 2 s. */
  get fps() {
    return this._arrivals.rate(performance.now() / 1000);
  }

  /** Median latency (tick to receipt) over the last 2 s, milliseconds. */
  get latencyMs() {
    return 1000 * this._latency.quantile(0.5);
  }

  _setStatus(s) {
    this.status = s;
    this.dispatchEvent(new CustomEvent("status", { detail: s }));
  }

  _onMessage(data) {
    let msg;
    try {
      msg = decodeMessage(data);
    } catch (e) {
      console.error("posecast: undecodable message", e);
      return;
    }
    if (msg.kind === "pose_frame") return this._onFrame(msg.frame);
    if (msg.kind !== "control") return;
    const m = msg.message;
    switch (m.type) {
      case "hello":
        this.hello = m;
        this.offset = m.server_time - Date.now() / 1000;
        break;
      case "schema":
        this.schema = m;
        this.ws.send(encodeClientMessage({ type: "subscribe", request_id: "viewer", characters: "all", encoding: this.encoding, channels: ["body", "face"] }));
        this.dispatchEvent(new CustomEvent("schema", { detail: m }));
        break;
      case "characters":
        this._applyTable(m);
        break;
      case "subscribed":
        this._setStatus("streaming");
        this.ping();
        break;
      case "pong": {
        const t0 = this._pings.get(m.id);
        if (t0 === undefined) break;
        this._pings.delete(m.id);
        const t1 = Date.now() / 1000;
        this.rtt = t1 - t0;
        this.offset = m.server_time - (t0 + t1) / 2;
        break;
      }
      case "bye":
        this._setStatus(`bye: ${m.code}`);
        break;
      case "error":
        if (m.code === "unauthorized" || m.code === "forbidden") this.refusal = m;
        else console.warn("posecast stream error", m);
        break;
      default:
        break; // unknown types are ignored (SPEC.md, Versioning)
    }
  }

  _applyTable(m) {
    if (m.full) {
      this.table = new Map(m.characters.map((c) => [c.index, c]));
    } else {
      for (const i of m.removed || []) this.table.delete(i);
      for (const c of m.added || []) this.table.set(c.index, c);
    }
    this.tableVersion = m.version;
    this.dispatchEvent(new CustomEvent("characters", { detail: [...this.table.values()] }));
  }

  _onFrame(frame) {
    if (!this.schema) return;
    const now = performance.now() / 1000;
    this.frames += 1;
    this._arrivals.push(now, 1);
    this._latency.push(now, Date.now() / 1000 + this.offset - frame.timestamp);
    const n = frame.count;
    const positions = forwardKinematics(this.schema, frame.rootPositions, frame.rotations, n);
    const ids = Array.from(frame.charIndices, (i) => (this.table.get(i) || { id: null }).id);
    this.last = { frame, ids, positions };
    this.dispatchEvent(new CustomEvent("frame", { detail: this.last }));
  }
}

/** The control socket: BML and emotions in, ack / feedback / warning / error out. */
export class ControlSocket extends EventTarget {
  constructor(options = {}) {
    super();
    this.key = options.key || "";
    this._n = 0;
    this._queue = [];
    this.status = "idle";
  }

  connect() {
    const ws = new WebSocket(socketUrl("/v1/control", this.key));
    this.ws = ws;
    this.refusal = null;
    this._setStatus("connecting");
    ws.onopen = () => {
      this._setStatus("open");
      for (const m of this._queue.splice(0)) ws.send(m);
    };
    ws.onmessage = (ev) => {
      let msg;
      try {
        msg = decodeMessage(ev.data);
      } catch (e) {
        return;
      }
      if (msg.kind !== "control") return;
      const m = msg.message;
      if (m.type === "error" && !m.request_id && (m.code === "unauthorized" || m.code === "forbidden")) {
        this.refusal = m; // the socket was refused: said once, not retried
        return;
      }
      if (["ack", "feedback", "warning", "error"].includes(m.type)) {
        this.dispatchEvent(new CustomEvent("message", { detail: m }));
      }
    };
    ws.onclose = () => {
      if (this._stopped) return;
      if (this.refusal) {
        this._setStatus("refused");
        this.dispatchEvent(new CustomEvent("refused", { detail: this.refusal }));
        return;
      }
      this._setStatus("closed");
      this._reconnect = setTimeout(() => this.connect(), 1000);
    };
  }

  _setStatus(s) {
    this.status = s;
    this.dispatchEvent(new CustomEvent("status", { detail: s }));
  }

  stop() {
    this._stopped = true;
    clearTimeout(this._reconnect);
    if (this.ws) this.ws.close();
  }

  send(message) {
    const text = encodeClientMessage(message);
    if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send(text);
    else this._queue.push(text);
  }

  nextId(prefix) {
    this._n += 1;
    return `${prefix}${Date.now().toString(36)}${this._n}`;
  }

  /** Send a BML block: `bml` is XML text or a JSON block object. Returns the request id. */
  sendBml(character, bml) {
    const request_id = this.nextId("r");
    const msg = { type: "bml", request_id, character };
    if (typeof bml === "string") msg.xml = bml;
    else msg.block = bml;
    this.send(msg);
    return request_id;
  }
}
