// The Record tab: record the selected character or the whole crowd on the server
// (POST /v1/recordings, control scope), stop early (POST /v1/recordings/{id}/stop), and
// download a take as BVH (one character) or USD (GET .../export, stream scope). Downloads
// go through fetch with the key in a header, then a blob link: the key is never put in a
// URL.

const el = (tag, attrs = {}, text = "") => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
};

export class RecordPanel {
  /**
   * @param {HTMLElement} root
   * @param {{api: Function, access: import("./keys.js").Access, log: Function,
   *          selected: () => string | null}} ctx
   */
  constructor(root, ctx) {
    this.root = root;
    this.ctx = ctx;
    this.active = null; // the recording being made (its last GET answer)
    this.takes = [];
    this.downloads = []; // {name, bytes} of every download, for tests
    root.innerHTML = `
      <h2>Record</h2>
      <div class="form-grid">
        <label for="rec-who">Who</label>
        <select id="rec-who"><option value="selected">the selected character</option><option value="all">every character</option></select>
        <label for="rec-seconds">Up to</label>
        <span class="row"><input id="rec-seconds" type="number" min="0.1" max="600" step="any" value="60"> s</span>
      </div>
      <div class="buttons">
        <button id="rec-start">● Record</button>
        <button id="rec-stop">■ Stop</button>
      </div>
      <p id="rec-status" class="hint"></p>
      <h2>Takes</h2>
      <ol id="rec-list" class="takes"></ol>`;
    this.$ = (id) => root.querySelector(`#${id}`);
    const { access } = ctx;
    access.gate(this.$("rec-start"), "control", "recording", () => {
      if (this.active) return "a recording is running";
      if (this.$("rec-who").value === "selected" && !this.ctx.selected()) return "select a character first";
      return null;
    });
    access.gate(this.$("rec-stop"), "control", "stopping a recording", () => (this.active ? null : "nothing is being recorded"));
    this.$("rec-start").addEventListener("click", () => this.start());
    this.$("rec-stop").addEventListener("click", () => this.stop());
    this.$("rec-who").addEventListener("change", () => access.refresh());
    this._timer = null;
  }

  async start() {
    const seconds = Number(this.$("rec-seconds").value);
    if (!(seconds > 0 && seconds <= 600)) {
      this.$("rec-status").textContent = "the length must be between 0.1 and 600 s";
      return;
    }
    const who = this.$("rec-who").value;
    const characters = who === "all" ? "all" : [this.ctx.selected()];
    try {
      const r = await this.ctx.api("POST", "/v1/recordings", { characters, seconds });
      this.active = r;
      this.ctx.log("record", `recording ${r.id} started (${who === "all" ? "every character" : characters[0]}, up to ${seconds} s)`);
      this.ctx.access.refresh();
      this._poll();
    } catch (e) {
      this.$("rec-status").textContent = e.message;
      this.ctx.log("error", `record: ${e.message}`);
    }
  }

  async stop() {
    if (!this.active) return;
    try {
      const r = await this.ctx.api("POST", `/v1/recordings/${this.active.id}/stop`);
      this.ctx.log("record", `recording ${r.id} stopped after ${r.frames} frames`);
      await this._finish(r);
    } catch (e) {
      this.ctx.log("error", `stop: ${e.message}`);
    }
  }

  _poll() {
    clearTimeout(this._timer);
    this._timer = setTimeout(async () => {
      if (!this.active) return;
      try {
        const r = await this.ctx.api("GET", `/v1/recordings/${this.active.id}`);
        if (r.status === "recording") {
          this.active = r;
          this.$("rec-status").textContent = `${r.id}: ${r.frames} frames (${(r.frames / r.fps).toFixed(1)} s) of ${r.characters.length || "…"} character(s)`;
          this._poll();
        } else await this._finish(r);
      } catch (e) {
        this.$("rec-status").textContent = e.message;
        this._poll();
      }
    }, 400);
  }

  async _finish(r) {
    clearTimeout(this._timer);
    this.active = null;
    this.$("rec-status").textContent = `${r.id}: ${r.status}, ${r.frames} frames${r.truncated ? " (truncated)" : ""}`;
    this.ctx.access.refresh();
    await this.refresh();
  }

  async refresh() {
    try {
      this.takes = await this.ctx.api("GET", "/v1/recordings");
    } catch (e) {
      return;
    }
    const ol = this.$("rec-list");
    ol.innerHTML = "";
    for (const t of [...this.takes].reverse()) {
      const li = el("li", { "data-id": t.id });
      li.appendChild(el("span", { class: "take" }, `${t.id} · ${t.status} · ${t.frames} frames · ${t.characters.length} char.`));
      if (t.status !== "recording" && t.frames > 0) {
        const who = el("select", { class: "take-character", "aria-label": "character of the BVH" });
        for (const c of t.characters) who.appendChild(el("option", { value: c }, c));
        const bvh = el("button", { class: "small", "data-format": "bvh" }, "BVH");
        const usd = el("button", { class: "small", "data-format": "usda" }, "USD");
        this.ctx.access.check(bvh, "stream", "downloading");
        this.ctx.access.check(usd, "stream", "downloading");
        bvh.title ||= "one character's take as BVH (metres, ZXY)";
        usd.title ||= "the take as USD (text, .usda): a SkelRoot per character";
        bvh.addEventListener("click", () => this.download(t.id, "bvh", who.value));
        usd.addEventListener("click", () => this.download(t.id, "usda", null));
        li.append(who, bvh, usd);
      }
      ol.appendChild(li);
    }
  }

  /** Fetch an export with the key in a header and save it through a blob link. */
  async download(id, format, character) {
    const q = new URLSearchParams({ format });
    if (character) q.set("character", character);
    const name = `${id}${character ? "-" + character : ""}.${format}`;
    try {
      const r = await this.ctx.api("GET", `/v1/recordings/${id}/export?${q}`, undefined, { raw: true });
      const blob = await r.blob();
      this.downloads.push({ name, bytes: blob.size });
      const a = el("a", { href: URL.createObjectURL(blob), download: name });
      document.body.appendChild(a);
      a.click();
      a.remove();
      setTimeout(() => URL.revokeObjectURL(a.href), 10000);
      this.ctx.log("record", `downloaded ${name} (${blob.size} bytes)`);
    } catch (e) {
      this.ctx.log("error", `download ${name}: ${e.message}`);
    }
  }
}
