// The API as the page uses it: the key from this tab's session storage, sent as the bearer header on
// requests and as the `rltrain.bearer` subprotocol on the events socket (never in a URL).

const KEY = "rltrain.key";
export const API = "/api/v1";

export class ApiError extends Error {
  constructor(status, body) {
    const error = (body && body.error) || {};
    super(error.message || `HTTP ${status}`);
    this.status = status;
    this.code = error.code;
    this.detail = error.detail;
  }
}

export function key() {
  return sessionStorage.getItem(KEY);
}

export function setKey(value) {
  if (value) sessionStorage.setItem(KEY, value);
  else sessionStorage.removeItem(KEY);
}

function headers(extra = {}, withKey = key()) {
  const h = { ...extra };
  if (withKey) h.Authorization = `Bearer ${withKey}`;
  return h;
}

export async function request(method, path, { body, query, withKey } = {}) {
  const url = new URL(API + path, location.origin);
  for (const [name, value] of Object.entries(query || {})) {
    if (value !== undefined && value !== null && value !== "") url.searchParams.set(name, value);
  }
  const init = { method, headers: headers(body ? { "Content-Type": "application/json" } : {}, withKey) };
  if (body !== undefined) init.body = JSON.stringify(body);
  const response = await fetch(url, init);
  const text = await response.text();
  const parsed = text ? JSON.parse(text) : null;
  if (!response.ok) throw new ApiError(response.status, parsed);
  return parsed;
}

export const get = (path, query) => request("GET", path, { query });
export const post = (path, body) => request("POST", path, { body: body === undefined ? {} : body });

// Whether the server asks for a key, and whether `candidate` is accepted: 'ok', 'wrong' or 'needed'.
// Without a candidate, /healthz says whether one is needed (no request is refused for want of it).
export async function checkKey(candidate) {
  if (!candidate) {
    const health = await fetch("/healthz").then((r) => r.json());
    if (health.auth !== false) return "needed";
  }
  try {
    await request("GET", "/jobs", { query: { limit: 1 }, withKey: candidate || null });
    return "ok";
  } catch (error) {
    if (error.status === 401 || error.status === 403) return candidate ? "wrong" : "needed";
    throw error;
  }
}

export async function download(path, filename) {
  const response = await fetch(API + path, { headers: headers() });
  if (!response.ok) throw new ApiError(response.status, await response.json().catch(() => null));
  const link = document.createElement("a");
  link.href = URL.createObjectURL(await response.blob());
  link.download = filename;
  link.click();
  setTimeout(() => URL.revokeObjectURL(link.href), 10_000);
}

// Follow a job's events after `after`; `onEvent` gets each parsed event. Returns a close function: after
// it, no event reaches `onEvent`. A socket still connecting is closed once it has opened, because Firefox
// reports one closed while it connects as an error (a connection it "can't establish").
export function followEvents(jobId, after, onEvent, onClose) {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  const protocols = key() ? ["rltrain.bearer", key()] : [];
  const socket = new WebSocket(`${scheme}//${location.host}${API}/jobs/${jobId}/events?after=${after}`, protocols);
  socket.onmessage = (message) => onEvent(JSON.parse(message.data));
  socket.onclose = (event) => onClose && onClose(event);
  return () => {
    socket.onmessage = null;
    if (socket.readyState === WebSocket.CONNECTING) socket.onopen = () => socket.close();
    else socket.close();
  };
}
