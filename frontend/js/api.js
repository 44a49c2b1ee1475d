// Talking to the bonedrill HTTP/websocket API (spec/api.md): the bearer token, JSON calls,
// uploads with progress, downloads through a Blob (so the Authorization header is sent).

const TOKEN_KEY = "bonedrill.token";
let pendingAsk = null;

export function getToken() {
  return sessionStorage.getItem(TOKEN_KEY);
}

export function forgetToken() {
  sessionStorage.removeItem(TOKEN_KEY);
}

/** Show the token dialog and resolve with the token entered (one dialog at a time). */
export function askToken(message, { error = false } = {}) {
  if (pendingAsk) return pendingAsk;
  const dialog = document.getElementById("token-dialog");
  const form = document.getElementById("token-form");
  const input = document.getElementById("token-input");
  const text = document.getElementById("token-message");
  if (message) text.textContent = message;
  text.classList.toggle("error", error);
  input.value = "";
  pendingAsk = new Promise((resolve) => {
    const onSubmit = (ev) => {
      const token = input.value.trim();
      if (!token) {
        ev.preventDefault();
        return;
      }
      sessionStorage.setItem(TOKEN_KEY, token);
      form.removeEventListener("submit", onSubmit);
      dialog.removeEventListener("cancel", onCancel);
      pendingAsk = null;
      resolve(token);
    };
    // Without a token nothing works: Escape does not dismiss the dialog.
    const onCancel = (ev) => ev.preventDefault();
    form.addEventListener("submit", onSubmit);
    dialog.addEventListener("cancel", onCancel);
  });
  if (!dialog.open) dialog.showModal();
  input.focus();
  return pendingAsk;
}

async function ensureToken() {
  return getToken() || askToken();
}

async function refused(status) {
  forgetToken();
  await askToken(
    status === 401
      ? "The server needs an access token."
      : "The token was not accepted by the server; enter it again.",
    { error: status === 403 },
  );
}

export class ApiError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
    this.detail = detail;
  }
}

/** The server's `detail` in words (a string, or pydantic's list of errors). */
export function detailText(body, fallback) {
  if (body && typeof body === "object" && "detail" in body) {
    const d = body.detail;
    if (typeof d === "string") return d;
    if (Array.isArray(d)) {
      return d
        .map((e) => {
          const loc = Array.isArray(e.loc) ? e.loc.filter((p) => p !== "body").join(".") : "";
          return loc ? `${loc}: ${e.msg}` : String(e.msg ?? JSON.stringify(e));
        })
        .join("; ");
    }
    return JSON.stringify(d);
  }
  return fallback;
}

async function errorOf(res) {
  const text = await res.text();
  let body = null;
  try {
    body = JSON.parse(text);
  } catch {
    /* not JSON */
  }
  const fallback = text && text.length < 300 ? text : `${res.status} ${res.statusText}`;
  return new ApiError(res.status, detailText(body, fallback));
}

/**
 * A call to the API with the bearer token; a 401/403 asks for the token again and retries.
 * Returns the parsed JSON answer, or the Response itself with `raw: true`.
 */
export async function api(path, { method = "GET", json, body, headers = {}, raw = false } = {}) {
  for (;;) {
    const token = await ensureToken();
    const h = { ...headers, Authorization: `Bearer ${token}` };
    let payload = body;
    if (json !== undefined) {
      h["Content-Type"] = "application/json";
      payload = JSON.stringify(json);
    }
    let res;
    try {
      res = await fetch(path, { method, headers: h, body: payload });
    } catch (exc) {
      throw new ApiError(0, `the server cannot be reached (${exc.message})`);
    }
    if (res.status === 401 || res.status === 403) {
      await refused(res.status);
      continue;
    }
    if (!res.ok) throw await errorOf(res);
    if (raw) return res;
    if (res.status === 204) return null;
    return res.json();
  }
}

/**
 * A multipart upload through XMLHttpRequest, for its upload progress events.
 * `onProgress(fraction)` gets 0..1 while the body is sent, then `null` while the server works.
 */
export async function upload(path, formData, onProgress) {
  for (;;) {
    const token = await ensureToken();
    const result = await new Promise((resolve, reject) => {
      const xhr = new XMLHttpRequest();
      xhr.open("POST", path);
      xhr.setRequestHeader("Authorization", `Bearer ${token}`);
      xhr.responseType = "text";
      xhr.upload.addEventListener("progress", (ev) => {
        if (ev.lengthComputable && onProgress) onProgress(ev.loaded / ev.total);
      });
      xhr.upload.addEventListener("load", () => onProgress && onProgress(null));
      xhr.addEventListener("load", () => resolve(xhr));
      xhr.addEventListener("error", () =>
        reject(new ApiError(0, "the upload failed: the server cannot be reached")),
      );
      xhr.addEventListener("abort", () => reject(new ApiError(0, "the upload was cancelled")));
      xhr.send(formData);
    });
    if (result.status === 401 || result.status === 403) {
      await refused(result.status);
      continue;
    }
    let body = null;
    try {
      body = JSON.parse(result.responseText);
    } catch {
      /* not JSON */
    }
    if (result.status < 200 || result.status >= 300) {
      throw new ApiError(
        result.status,
        detailText(body, `${result.status} ${result.statusText || "error"}`),
      );
    }
    return body;
  }
}

/** Fetch with the token and save the answer as a file (a Blob behind an <a download>). */
export async function download(path, fallbackName) {
  const res = await api(path, { raw: true });
  const blob = await res.blob();
  const cd = res.headers.get("Content-Disposition") || "";
  const m = /filename="?([^";]+)"?/i.exec(cd);
  const name = m ? m[1] : fallbackName;
  const url = URL.createObjectURL(blob);
  const a = document.createElement("a");
  a.href = url;
  a.download = name;
  a.hidden = true;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 30_000);
  return name;
}

/** The websocket URL of an API path, with `?token=`. */
export function wsUrl(path) {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const sep = path.includes("?") ? "&" : "?";
  return `${proto}//${location.host}${path}${sep}token=${encodeURIComponent(getToken() || "")}`;
}

let metaCache = null;

/**
 * Names and colours of the drilling states and layers, from GET /api/meta (one source on the
 * server, services/labels.py). Loaded once; `meta()` returns it afterwards.
 */
export async function loadMeta() {
  if (!metaCache) metaCache = await api("/api/meta");
  return metaCache;
}

/** The loaded meta table (null before `loadMeta` has answered). */
export function meta() {
  return metaCache;
}

/** A state's name ("cortical 2") from the meta table. */
export function stateName(code) {
  const s = metaCache && metaCache.states.find((x) => x.code === Number(code));
  return s ? s.name : String(code);
}

export { ensureToken };
