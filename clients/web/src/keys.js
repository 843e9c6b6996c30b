// API keys, requests and what the key may do.
//
// The key lives in sessionStorage only (this tab, until it closes): a key given in the
// page URL (/?key=KEY, for links and scripts) is moved there at once and the URL rewritten
// without it, so it never stays in the address bar, the history or a bookmark. When the
// server has keys and none (or a wrong one) is stored, the page asks for one.
//
// GET /v1/whoami says which scopes the key has (stream < control < admin); every control
// that needs more is disabled with a tooltip saying which scope it needs (Access.gate).

const STORE = "posecast.key";

/** The session's API key. */
export class KeyStore {
  /** @param {Storage} [storage] */
  constructor(storage = window.sessionStorage) {
    this.storage = storage;
  }

  /** Move a `key` query parameter of the page URL into the store, and drop it from the URL. */
  adoptFromUrl(location = window.location, history = window.history) {
    const url = new URL(location.href);
    if (!url.searchParams.has("key")) return false;
    const key = url.searchParams.get("key") || "";
    url.searchParams.delete("key");
    if (key) this.set(key);
    history.replaceState(history.state, "", url.pathname + (url.search || "") + url.hash);
    return true;
  }

  get key() {
    return this.storage.getItem(STORE) || "";
  }

  set(key) {
    if (key) this.storage.setItem(STORE, key);
    else this.storage.removeItem(STORE);
  }

  clear() {
    this.storage.removeItem(STORE);
  }
}

/** A failed request: `status` (0: the server could not be reached), `code`, `message`. */
export class ApiError extends Error {
  constructor(status, code, message) {
    super(message);
    this.status = status;
    this.code = code;
  }
}

/**
 * A request function bound to a key store: `api(method, path, body?)` sends JSON (or the
 * body as is when it is a string, with `contentType`), returns the parsed JSON (or text),
 * and throws ApiError with the server's error code and message.
 */
export function makeApi(keys) {
  async function send(method, path, body, options = {}) {
    const headers = {};
    const key = keys.key;
    if (key) headers.Authorization = `Bearer ${key}`;
    const init = { method, headers };
    if (body !== undefined) {
      if (typeof body === "string") {
        headers["Content-Type"] = options.contentType || "text/plain";
        init.body = body;
      } else {
        headers["Content-Type"] = "application/json";
        init.body = JSON.stringify(body);
      }
    }
    let r;
    try {
      r = await fetch(path, init);
    } catch (e) {
      const err = new ApiError(0, "unreachable", `the server cannot be reached (${e.message})`);
      err.cause = e.message;
      throw err;
    }
    if (options.raw && r.ok) return r;
    const json = r.headers.get("content-type")?.includes("json");
    const data = json ? await r.json().catch(() => null) : await r.text();
    if (!r.ok) {
      const err = data && data.error;
      throw new ApiError(r.status, err ? err.code : `http_${r.status}`, err ? err.message : `HTTP ${r.status}`);
    }
    return data;
  }
  return send;
}

const RANK = { stream: 0, control: 1, admin: 2 };
const NEEDS = {
  stream: "watching the stream",
  control: "controlling characters",
  admin: "managing the crowd",
};

/** What the current key may do, and the controls that depend on it. */
export class Access extends EventTarget {
  constructor() {
    super();
    this.scopes = new Set();
    this.keysRequired = false;
    this.principal = null;
    this.known = false;
    this._gated = [];
  }

  /** Take a GET /v1/whoami answer. */
  set(whoami) {
    this.scopes = new Set(whoami.scopes || []);
    this.keysRequired = !!whoami.keys_required;
    this.principal = whoami.principal || null;
    this.known = true;
    this.refresh();
    this.dispatchEvent(new Event("change"));
  }

  allows(scope) {
    for (const s of this.scopes) if (RANK[s] >= RANK[scope]) return true;
    return false;
  }

  /** Why `what` is not allowed (null when it is). */
  reason(scope, what) {
    if (this.allows(scope)) return null;
    if (!this.known) return "waiting for the server";
    const have = [...this.scopes].sort().join(", ") || "none";
    return `${what || NEEDS[scope]} needs an API key with scope '${scope}' (this key has: ${have})`;
  }

  /**
   * Enable `el` only when the key has `scope`; when it has not, the element is disabled
   * and its tooltip says why. `extra()` may add a reason of its own (or return null).
   */
  gate(el, scope, what, extra = null) {
    const entry = { el, scope, what, extra, title: el.getAttribute("title") || "" };
    this._gated.push(entry);
    this._apply(entry);
    return el;
  }

  /** Apply the rule to `el` once, without keeping it (elements of lists rebuilt on change). */
  check(el, scope, what) {
    this._apply({ el, scope, what, extra: null, title: el.getAttribute("title") || "" });
    return el;
  }

  refresh() {
    for (const g of this._gated) this._apply(g);
  }

  _apply(g) {
    const why = this.reason(g.scope, g.what) || (g.extra ? g.extra() : null);
    g.el.disabled = !!why;
    g.el.classList.toggle("denied", !!why && !this.allows(g.scope));
    if (why) g.el.setAttribute("title", why);
    else if (g.title) g.el.setAttribute("title", g.title);
    else g.el.removeAttribute("title");
  }
}

/**
 * Ask for an API key in a modal dialog. Resolves with the key typed (never stored in the
 * URL), or null when cancelled (cancelling is offered only when `cancellable`).
 */
export function promptForKey({ message = "", error = "", cancellable = false } = {}) {
  return new Promise((resolve) => {
    const dlg = document.createElement("dialog");
    dlg.id = "key-dialog";
    dlg.innerHTML = `
      <form method="dialog">
        <h2>API key</h2>
        <p class="why"></p>
        <label>Key <input id="key-input" type="password" autocomplete="off" spellcheck="false" required></label>
        <p class="error"></p>
        <p class="hint">Kept for this tab only (session storage); it is sent in the
          Authorization header, and as <code>?key=</code> on the two sockets, whose browser API
          cannot set headers.</p>
        <menu>
          ${cancellable ? '<button value="cancel" id="key-cancel" formnovalidate>Cancel</button>' : ""}
          <button value="ok" id="key-ok">Use key</button>
        </menu>
      </form>`;
    dlg.querySelector(".why").textContent = message || "This server needs an API key.";
    dlg.querySelector(".error").textContent = error || "";
    document.body.appendChild(dlg);
    const input = dlg.querySelector("#key-input");
    dlg.addEventListener("cancel", (e) => {
      if (!cancellable) e.preventDefault();
    });
    dlg.addEventListener("close", () => {
      const key = dlg.returnValue === "ok" ? input.value.trim() : null;
      dlg.remove();
      resolve(key || null);
    });
    dlg.showModal();
    input.focus();
  });
}
