// The Crowd tab: add, edit and delete characters (admin scope): id, name, a profile preset
// and its fields, the position (typed, or picked by clicking the floor, with a ghost ring
// and a heading arrow following the pointer), the heading and the level of detail. Every
// change goes through the REST API (POST, PATCH, DELETE /v1/characters); the crowd on the
// screen changes when the stream says so.

const el = (tag, attrs = {}, text = "") => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
};

const LODS = [
  [0, "0: full (posture noise)"],
  [1, "1: no posture noise"],
  [2, "2"],
  [3, "3"],
];
const DEG = Math.PI / 180;

export class CrowdPanel {
  /**
   * @param {HTMLElement} root
   * @param {{api: Function, access: import("./keys.js").Access, view: import("./scene.js").CrowdView,
   *          log: (kind: string, text: string) => void, select: (id: string) => void}} ctx
   */
  constructor(root, ctx) {
    this.root = root;
    this.ctx = ctx;
    this.presets = {};
    this.fieldDocs = {};
    this.selected = null;
    this.mode = null; // "add" | "edit"
    this.editing = null; // the character being edited (its GET answer)
    this.placing = false;
    root.innerHTML = `
      <h2>Crowd <span id="crowd-count" class="dim"></span></h2>
      <div class="buttons">
        <button id="crowd-add" title="then click on the floor where it should stand">Add character…</button>
        <button id="crowd-edit">Edit selected</button>
        <button id="crowd-delete">Delete selected</button>
      </div>
      <form id="char-form" hidden autocomplete="off">
        <h3 id="form-title">New character</h3>
        <div class="form-grid">
          <label for="f-id">Id</label><input id="f-id" placeholder="(generated)" maxlength="128" pattern="[A-Za-z0-9_][A-Za-z0-9_.:\\-]{0,127}">
          <label for="f-name">Name</label><input id="f-name" maxlength="128" placeholder="(the id)">
          <label for="f-preset">Preset</label><select id="f-preset"></select>
          <label for="f-x">Position</label>
          <span class="row">x <input id="f-x" type="number" step="0.1" value="0"> z <input id="f-z" type="number" step="0.1" value="0">
            <button type="button" id="f-pick" title="click on the floor">Pick on floor</button></span>
          <label for="f-heading">Heading °</label>
          <span class="row"><input id="f-heading" type="number" step="5" min="-180" max="180" value="0">
            <input id="f-heading-range" type="range" min="-180" max="180" step="5" value="0" aria-label="heading"></span>
          <label for="f-lod">Detail</label><select id="f-lod"></select>
        </div>
        <details id="f-fields"><summary>Profile fields</summary><div id="f-profile" class="form-grid"></div></details>
        <p id="f-hint" class="hint"></p>
        <p id="f-error" class="form-error"></p>
        <div class="buttons">
          <button type="submit" id="f-save">Create</button>
          <button type="button" id="f-cancel">Cancel</button>
        </div>
      </form>`;
    this.$ = (id) => root.querySelector(`#${id}`);
    for (const [v, t] of LODS) this.$("f-lod").appendChild(el("option", { value: String(v) }, t));
    const { access } = ctx;
    access.gate(this.$("crowd-add"), "admin", "adding characters");
    access.gate(this.$("crowd-edit"), "admin", "editing characters", () => (this.selected ? null : "select a character first"));
    access.gate(this.$("crowd-delete"), "admin", "deleting characters", () => (this.selected ? null : "select a character first"));
    this.$("crowd-add").addEventListener("click", () => this.openAdd());
    this.$("crowd-edit").addEventListener("click", () => this.openEdit(this.selected));
    this.$("crowd-delete").addEventListener("click", () => this.remove(this.selected));
    this.$("f-pick").addEventListener("click", () => this.pickOnFloor());
    this.$("f-cancel").addEventListener("click", () => this.close());
    this.$("f-preset").addEventListener("change", () => this._fillFields(this.presets[this.$("f-preset").value] || {}));
    const heading = this.$("f-heading"), range = this.$("f-heading-range");
    heading.addEventListener("input", () => { range.value = heading.value; this._ghost(); });
    range.addEventListener("input", () => { heading.value = range.value; this._ghost(); });
    for (const id of ["f-x", "f-z"]) this.$(id).addEventListener("input", () => this._ghost());
    this.$("char-form").addEventListener("submit", (e) => {
      e.preventDefault();
      this.save();
    });
    window.addEventListener("keydown", (e) => {
      if (e.key === "Escape" && this.placing) this.stopPicking();
    });
  }

  async load() {
    try {
      const p = await this.ctx.api("GET", "/v1/profiles");
      this.presets = p.presets;
      this.fieldDocs = p.fields;
      const sel = this.$("f-preset");
      sel.innerHTML = "";
      for (const name of Object.keys(this.presets)) sel.appendChild(el("option", { value: name }, name));
      this._fillFields(this.presets.default || {});
    } catch (e) {
      this.ctx.log("error", `profiles: ${e.message}`);
    }
  }

  setCount(n) {
    this.$("crowd-count").textContent = `(${n})`;
  }

  select(id) {
    this.selected = id;
    this.ctx.access.refresh();
  }

  // ------------------------------------------------------------------ the form
  openAdd() {
    this.mode = "add";
    this.editing = null;
    this.$("form-title").textContent = "New character";
    this.$("f-save").textContent = "Create";
    this.$("f-id").disabled = false;
    this.$("f-id").value = "";
    this.$("f-name").value = "";
    this.$("f-heading").value = this.$("f-heading-range").value = "0";
    this.$("f-lod").value = "0";
    this.$("f-preset").value = "default";
    this._fillFields(this.presets.default || {});
    this.$("f-error").textContent = "";
    this.$("char-form").hidden = false;
    this.pickOnFloor();
  }

  async openEdit(id) {
    if (!id) return;
    let c;
    try {
      c = await this.ctx.api("GET", `/v1/characters/${encodeURIComponent(id)}`);
    } catch (e) {
      this.ctx.log("error", `${id}: ${e.message}`);
      return;
    }
    this.mode = "edit";
    this.editing = c;
    this.$("form-title").textContent = `Edit ${c.name} (${c.id})`;
    this.$("f-save").textContent = "Save";
    this.$("f-id").value = c.id;
    this.$("f-id").disabled = true;
    this.$("f-name").value = c.name;
    this.$("f-x").value = c.position[0].toFixed(2);
    this.$("f-z").value = c.position[2].toFixed(2);
    const deg = Math.round(((c.heading / DEG + 540) % 360) - 180);
    this.$("f-heading").value = this.$("f-heading-range").value = String(deg);
    this.$("f-lod").value = String(c.lod);
    const preset = c.profile.name in this.presets ? c.profile.name : "default";
    this.$("f-preset").value = preset;
    this._fillFields(c.profile);
    this.$("f-error").textContent = "";
    this.$("f-hint").textContent = "";
    this.$("char-form").hidden = false;
    this._ghost();
  }

  close() {
    this.stopPicking();
    this.mode = null;
    this.editing = null;
    this.$("char-form").hidden = true;
    this.ctx.view.setGhost(null);
  }

  _fillFields(profile) {
    const box = this.$("f-profile");
    box.innerHTML = "";
    for (const [name, value] of Object.entries(profile)) {
      if (name === "name") continue;
      const id = `pf-${name}`;
      const label = el("label", { for: id, title: this.fieldDocs[name] || "" }, name.replace(/_/g, " "));
      let input;
      if (typeof value === "boolean") {
        input = el("input", { id, type: "checkbox", "data-field": name, "data-kind": "bool" });
        input.checked = value;
      } else if (Array.isArray(value)) {
        input = el("input", { id, "data-field": name, "data-kind": "list", placeholder: "(all)" });
        input.value = value.join(", ");
      } else {
        input = el("input", { id, type: "number", step: "any", "data-field": name, "data-kind": "number" });
        input.value = String(value);
      }
      input.title = this.fieldDocs[name] || "";
      box.append(label, input);
    }
  }

  /** The profile the form describes: {preset, field: value, ...}. */
  profile() {
    const out = { preset: this.$("f-preset").value };
    for (const input of this.$("f-profile").querySelectorAll("[data-field]")) {
      const f = input.dataset.field;
      if (input.dataset.kind === "bool") out[f] = input.checked;
      else if (input.dataset.kind === "list") out[f] = input.value.split(",").map((s) => s.trim()).filter(Boolean);
      else {
        const v = Number(input.value);
        if (input.value.trim() === "" || !Number.isFinite(v)) throw new Error(`profile field ${f}: not a number`);
        out[f] = v;
      }
    }
    return out;
  }

  _placement() {
    const x = Number(this.$("f-x").value), z = Number(this.$("f-z").value);
    const h = Number(this.$("f-heading").value);
    if (![x, z, h].every(Number.isFinite)) throw new Error("position and heading must be numbers");
    return { position: [x, 0, z], heading: h * DEG };
  }

  _ghost(at = null) {
    if (this.$("char-form").hidden) return;
    const x = at ? at.x : Number(this.$("f-x").value), z = at ? at.z : Number(this.$("f-z").value);
    const h = Number(this.$("f-heading").value) * DEG;
    if ([x, z, h].every(Number.isFinite)) this.ctx.view.setGhost({ x, z, heading: h });
  }

  // ------------------------------------------------------------------ the floor
  pickOnFloor() {
    const view = this.ctx.view;
    this.placing = true;
    this.$("f-hint").textContent = "Click on the floor where the character should stand (Esc: keep the typed position).";
    this.root.classList.add("placing");
    document.body.classList.add("placing");
    view.onFloorMove = (p) => p && this._ghost(p);
    view.onFloorClick = (p) => {
      this.$("f-x").value = p.x.toFixed(2);
      this.$("f-z").value = p.z.toFixed(2);
      this.stopPicking();
      this.$("f-hint").textContent = `Placed at x ${p.x.toFixed(2)}, z ${p.z.toFixed(2)} m; set the heading, then ${this.mode === "add" ? "Create" : "Save"}.`;
      this._ghost();
    };
  }

  stopPicking() {
    this.placing = false;
    this.root.classList.remove("placing");
    document.body.classList.remove("placing");
    this.ctx.view.onFloorClick = null;
    this.ctx.view.onFloorMove = null;
    this._ghost();
  }

  // ------------------------------------------------------------------ requests
  async save() {
    const err = this.$("f-error");
    err.textContent = "";
    let body;
    try {
      body = { ...this._placement(), profile: this.profile(), lod: Number(this.$("f-lod").value) };
    } catch (e) {
      err.textContent = e.message;
      return;
    }
    const name = this.$("f-name").value.trim();
    if (name) body.name = name;
    const { api, log } = this.ctx;
    try {
      if (this.mode === "add") {
        const id = this.$("f-id").value.trim();
        if (id) body.id = id;
        const c = await api("POST", "/v1/characters", body);
        log("admin", `created ${c.name} (${c.id}) at x ${c.position[0].toFixed(2)}, z ${c.position[2].toFixed(2)}`);
        // the stream may announce it before or after this answer: select it now, and again
        // (with its name) when the stream's table has it
        this.pendingSelect = c.id;
        this.lastCreated = c;
        this.ctx.select(c.id);
      } else if (this.mode === "edit" && this.editing) {
        const id = this.editing.id;
        const c = await api("PATCH", `/v1/characters/${encodeURIComponent(id)}`, body);
        log("admin", `updated ${c.name} (${c.id})`);
      }
      this.close();
    } catch (e) {
      err.textContent = e.message;
      log("error", `${this.mode === "add" ? "create" : "update"}: ${e.code ? e.code + ": " : ""}${e.message}`);
    }
  }

  async remove(id) {
    if (!id) return;
    const b = this.$("crowd-delete");
    if (!b.dataset.confirm) {
      // a second click within 4 s confirms (no browser dialog)
      b.dataset.confirm = id;
      b.textContent = `Really delete ${id}?`;
      b.classList.add("danger");
      setTimeout(() => this._resetDelete(), 4000);
      return;
    }
    const target = b.dataset.confirm;
    this._resetDelete();
    try {
      await this.ctx.api("DELETE", `/v1/characters/${encodeURIComponent(target)}`);
      this.ctx.log("admin", `deleted ${target}`);
      if (this.ctx.deleted) this.ctx.deleted(target);
    } catch (e) {
      this.ctx.log("error", `delete ${target}: ${e.message}`);
    }
  }

  _resetDelete() {
    const b = this.$("crowd-delete");
    delete b.dataset.confirm;
    b.textContent = "Delete selected";
    b.classList.remove("danger");
  }
}
