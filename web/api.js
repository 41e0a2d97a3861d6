// The page's one way to the daemon: the public API under /api/v1, with the token of this
// browser session on every call (a header where it can be set, `access_token` on the
// stream, image and WebSocket URLs), errors as the API's own message, and a signal when
// the daemon cannot be reached at all.

export const API = "/api/v1";
const KEY = "gaze-token";

let token = sessionStorage.getItem(KEY) || "";

/** The daemon's events seen by the page: "unreachable", "reachable", "unauthorized". */
export const link = new EventTarget();
let reachable = true;

export function getToken() { return token; }

export function setToken(t) {
  token = t || "";
  if (token) sessionStorage.setItem(KEY, token); else sessionStorage.removeItem(KEY);
}

/** An error the API answered, with its code and message. */
export class ApiError extends Error {
  constructor(status, code, message) {
    super(message);
    this.status = status;
    this.code = code;
  }
}

function authHeaders(extra = {}) {
  const h = { ...extra };
  if (token) h.authorization = "Bearer " + token;
  return h;
}

export function markReachable(yes) {
  if (yes === reachable) return;
  reachable = yes;
  link.dispatchEvent(new Event(yes ? "reachable" : "unreachable"));
}

/** A URL with the token in its query, for what cannot send a header. */
export function withToken(url) {
  if (!token) return url;
  return url + (url.includes("?") ? "&" : "?") + "access_token=" + encodeURIComponent(token);
}

/** The API's error from a reply, or a plain one when the reply is not in the API's shape. */
async function errorOf(r) {
  let body = null;
  try { body = await r.json(); } catch { /* not JSON */ }
  const e = body && body.error;
  if (e && typeof e.message === "string") return new ApiError(r.status, e.code || "error", e.message);
  return new ApiError(r.status, "http_" + r.status, `the daemon answered ${r.status} ${r.statusText}`);
}

/**
 * Calls the API: `call("POST", "/look", {instruction})`. Resolves with the JSON body (or
 * the Response for `raw`); rejects with an ApiError carrying the API's message, or with
 * an ApiError of code "unreachable" when no answer came.
 */
export async function call(method, path, body, { raw = false, signal } = {}) {
  const opts = { method, headers: authHeaders(), signal };
  if (body !== undefined) {
    opts.headers["content-type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  let r;
  try {
    r = await fetch(API + path, opts);
  } catch (e) {
    if (e.name === "AbortError") throw e;
    markReachable(false);
    throw new ApiError(0, "unreachable", "the daemon does not answer; the page retries by itself");
  }
  markReachable(true);
  if (!r.ok) {
    const err = await errorOf(r);
    if (r.status === 401 && path !== "/auth") link.dispatchEvent(new CustomEvent("unauthorized", { detail: err }));
    throw err;
  }
  if (raw) return r;
  return r.status === 204 ? null : r.json();
}

/** Checks a token with the daemon: resolves with GET /auth's answer, rejects with the API's message. */
export async function checkToken(candidate) {
  const headers = candidate ? { authorization: "Bearer " + candidate } : {};
  let r;
  try {
    r = await fetch(API + "/auth", { headers });
  } catch {
    markReachable(false);
    throw new ApiError(0, "unreachable", "the daemon does not answer");
  }
  markReachable(true);
  if (!r.ok) throw await errorOf(r);
  return r.json();
}

/**
 * The WebSocket of state and events, reconnecting by itself (1 s, growing to 5 s). `on`
 * gets every message; `onStatus(open)` each open and close.
 */
export function openSocket(on, onStatus) {
  let ws = null, delay = 1000, closed = false, timer = null;
  const connect = () => {
    const scheme = location.protocol === "https:" ? "wss://" : "ws://";
    ws = new WebSocket(scheme + location.host + withToken(API + "/ws"));
    ws.onopen = () => { delay = 1000; markReachable(true); onStatus(true); };
    ws.onmessage = (m) => { try { on(JSON.parse(m.data)); } catch (e) { console.warn("bad message", e); } };
    ws.onclose = () => {
      onStatus(false);
      if (closed) return;
      timer = setTimeout(connect, delay);
      delay = Math.min(delay * 1.6, 5000);
    };
  };
  connect();
  return {
    /** Closes and reconnects at once (after a new token, or when the daemon is back). */
    restart() { clearTimeout(timer); delay = 1000; if (ws) { ws.onclose = null; ws.close(); } onStatus(false); connect(); },
    close() { closed = true; clearTimeout(timer); if (ws) ws.close(); },
    get open() { return ws && ws.readyState === WebSocket.OPEN; },
  };
}
