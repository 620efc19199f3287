// The insitu public HTTP API (/api/v1) as any AR client speaks it: bearer token, JSON
// errors {error, detail}, GLB meshes, job progress as Server-Sent Events.
export const API = '/api/v1';
const KEY = 'insitu.token';

export class ApiError extends Error {
  constructor(status, kind, detail) {
    super(detail);
    this.status = status;
    this.kind = kind;
  }
}

export const token = {
  get: () => sessionStorage.getItem(KEY),
  set: (t) => sessionStorage.setItem(KEY, t),
  clear: () => sessionStorage.removeItem(KEY),
};

let onUnauthorized = () => {};
export function whenUnauthorized(fn) { onUnauthorized = fn; }

export const path = (...parts) => parts.map(encodeURIComponent).join('/');

// fetch(API + rel) with the token; a non-2xx answer throws ApiError with the server's words.
export async function api(rel, { method = 'GET', body, raw = false, signal, auth } = {}) {
  const headers = { Authorization: `Bearer ${auth ?? token.get() ?? ''}` };
  const init = { method, headers, signal };
  if (body !== undefined) {
    headers['Content-Type'] = 'application/json';
    init.body = JSON.stringify(body);
  }
  let res;
  try {
    res = await fetch(API + rel, init);
  } catch (e) {
    if (e.name === 'AbortError') throw e;
    throw new ApiError(0, 'NetworkError', `the server cannot be reached (${e.message})`);
  }
  if (!res.ok) {
    let kind = `HTTP ${res.status}`, detail = res.statusText || 'request failed';
    try {
      const j = await res.json();
      kind = j.error ?? kind;
      detail = typeof j.detail === 'string' ? j.detail : JSON.stringify(j.detail ?? j);
    } catch { /* not JSON */ }
    if (res.status === 401 && auth === undefined) onUnauthorized();
    throw new ApiError(res.status, kind, detail);
  }
  if (raw) return res;
  if (res.status === 204) return null;
  return res.json();
}

export async function bytes(rel, opts) {
  const res = await api(rel, { ...opts, raw: true });
  return res.arrayBuffer();
}

// Server-Sent Events over fetch (EventSource cannot send the bearer header).
export async function* events(rel, signal) {
  const res = await api(rel, { raw: true, signal });
  const reader = res.body.pipeThrough(new TextDecoderStream()).getReader();
  let buf = '';
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buf += value.replace(/\r\n/g, '\n');
    let end;
    while ((end = buf.indexOf('\n\n')) >= 0) {
      const block = buf.slice(0, end);
      buf = buf.slice(end + 2);
      let event = 'message';
      const data = [];
      for (const line of block.split('\n')) {
        if (line.startsWith('data:')) data.push(line.slice(5).trimStart());
        else if (line.startsWith('event:')) event = line.slice(6).trim();
      }
      if (data.length) yield { event, data: JSON.parse(data.join('\n')) };
    }
  }
}
