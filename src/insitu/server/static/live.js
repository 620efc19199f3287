// A live session in the viewer: while a device streams into the space, the mesh grows chunk
// by chunk (GET .../live/mesh?since=SEQ, every 0.5 s) and the device's camera frustum moves
// (its newest pose and intrinsics). The same public API any client uses (docs/live-protocol.md).
//
// Search while scanning (search(text)): the live chunks are painted with the heat colours of
// GET .../live/search/heat. Relevance is standardised over the whole live scene, so a new
// frame can change it anywhere, not only in the chunks it touched: whenever the mesh drawn
// has moved on past the answer painted, or frames were fused after the scene it searched,
// the search is sent again (one request at a time), rather than only new chunks scored. An answer's colours are kept per chunk revision, so a
// chunk whose delta arrives after its answer is painted at once; a chunk with no answer yet
// is drawn grey (as the heat map draws what is below its range) until the next one.
import * as THREE from 'three';
import { api, path, ApiError } from './api.js';

const POLL_MS = 500;
const FRUSTUM_DEPTH_M = 0.4;

// What the heat map draws below its range: a dim grey of the surface's own colours (the
// server's insitu.query.heat_colors below `heat_low`).
function grey(rgb) {
  const out = new Uint8Array(rgb.length);
  for (let i = 0; i < rgb.length; i += 3) {
    const g = Math.round(40 + 0.5 * (0.299 * rgb[i] + 0.587 * rgb[i + 1] + 0.114 * rgb[i + 2]));
    out[i] = out[i + 1] = out[i + 2] = g;
  }
  return out;
}

function decode(b64, Type) {
  const bin = atob(b64);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Type(bytes.buffer);
}

export class LiveView {
  constructor(view, onStatus) {
    this.view = view;
    this.onStatus = onStatus;
    this.group = new THREE.Group();    // chunk meshes, in the world frame
    this.frustum = new THREE.LineSegments(
      new THREE.BufferGeometry(), new THREE.LineBasicMaterial({ color: 0xffb300 }));
    this.frustum.visible = false;
    this.view.world.add(this.group, this.frustum);
    this.chunks = new Map();
    this.space = null; this.seq = 0; this.timer = null; this.status = null; this.framed = false;
    this.heat = null;  // {text, seq, answers: key -> {revision, colors}, busy, first}
    this.onHeat = null;  // called with every heat answer after the first
  }

  // Send ``text`` to the live scene's search and paint its heat map on the live chunks, now
  // and as chunks arrive; resolves with the first answer (the ranked objects), rejects with
  // its error. search(null) ends it and gives the chunks their colours back.
  search(text) {
    if (!text) { this.heat = null; this.paintAll(); return Promise.resolve(null); }
    const first = {};
    const done = new Promise((resolve, reject) => { first.resolve = resolve; first.reject = reject; });
    this.heat = { text, seq: -1, fused: 0, answers: new Map(), busy: false, first };
    this.queryHeat();
    return done;
  }

  async queryHeat() {
    const h = this.heat, space = this.space;
    if (!h || h.busy || space === null) return;
    h.busy = true;
    try {
      const r = await api(`/spaces/${path(space)}/live/search/heat?text=${encodeURIComponent(h.text)}&top_k=20`);
      if (h !== this.heat || space !== this.space) return;
      h.seq = r.seq; h.fused = r.fused;
      h.answers = new Map(r.chunks.map((c) => [c.key.join(','), { revision: c.revision, colors: decode(c.colors, Uint8Array) }]));
      this.paintAll();
      const { chunks, ...result } = r;
      if (h.first) { h.first.resolve(result); h.first = null; } else this.onHeat?.(result);
    } catch (e) {
      if (h.first) { h.first.reject(e); h.first = null; if (h === this.heat) this.heat = null; }
      else if (!(e instanceof ApiError) || e.status !== 404) console.warn('live search:', e.message);
    } finally {
      h.busy = false;
    }
    this.heatAgain();
  }

  // Search again when the answer painted is older than the mesh drawn or than the frames
  // fused (its scene may have been built before the last frames that the mesh shows).
  heatAgain() {
    const h = this.heat;
    if (h && !h.busy && !h.first && (this.seq > h.seq || (this.status?.fused ?? 0) > h.fused)) this.queryHeat();
  }

  // A chunk's colours: its heat colours when the answer painted is for its revision; grey
  // while searching without one; else its own.
  paint(mesh) {
    const { rgb, key, revision } = mesh.userData;
    let colors = rgb, heated = false;
    if (this.heat) {
      const a = this.heat.answers.get(key);
      heated = !!a && a.revision === revision && a.colors.length === rgb.length;
      colors = heated ? a.colors : grey(rgb);
    }
    mesh.geometry.setAttribute('color', new THREE.BufferAttribute(colors, 3, true));
    mesh.userData.heated = heated;
  }

  paintAll() {
    let painted = 0;
    for (const m of this.chunks.values()) { this.paint(m); painted += m.userData.heated; }
    document.body.dataset.liveHeat = this.heat ? `${this.heat.seq}:${painted}/${this.chunks.size}` : '';
    this.view.dirty = true;
  }

  // Follow ``space``'s live session, if it has one (polls until it ends).
  watch(space) {
    this.stop();
    this.space = space;
    this.poll();
  }

  stop() {
    clearTimeout(this.timer);
    this.timer = null; this.space = null; this.status = null; this.heat = null;
    this.reset();
    document.body.dataset.live = '';
    document.body.dataset.liveHeat = '';
  }

  // Every POLL_MS: is the space being scanned (GET /live, never a 404 to log), and if so its
  // mesh chunks changed since the last answer and the device's pose.
  async poll() {
    const space = this.space;
    if (space === null) return;
    try {
      const { data } = await api('/live');
      const status = data.find((s) => s.space.toLowerCase() === space.toLowerCase()) ?? null;
      if (status && status.session !== this.status?.session) this.reset();
      if (status) {
        const delta = await api(`/spaces/${path(space)}/live/mesh?since=${this.seq}`);
        if (space !== this.space) return;
        this.apply(delta);
        this.drawFrustum(status);
        document.body.dataset.live = `${status.session}:${delta.seq}:${this.chunks.size}`;
      }
      const ended = this.status && !status;
      this.status = status;
      if (ended) { document.body.dataset.live = ''; document.body.dataset.liveHeat = ''; this.heat = null; }
      if (status || ended) this.onStatus?.(status);
      this.heatAgain();
    } catch (e) {
      if (!(e instanceof ApiError) || e.status !== 404) console.warn('live view:', e.message);
    }
    if (space === this.space) this.timer = setTimeout(() => this.poll(), POLL_MS);
  }

  reset() {
    for (const m of this.chunks.values()) { this.group.remove(m); m.geometry.dispose(); }
    this.chunks.clear();
    if (this.heat) { this.heat.answers = new Map(); this.heat.seq = -1; }  // another session's
    this.seq = 0; this.framed = false; this.frustum.visible = false;
    this.view.dirty = true;
  }

  apply(delta) {
    for (const c of delta.chunks) {
      const key = c.key.join(',');
      const old = this.chunks.get(key);
      if (old) { this.group.remove(old); old.geometry.dispose(); this.chunks.delete(key); }
      if (!c.n_faces) continue;
      const g = new THREE.BufferGeometry();
      g.setAttribute('position', new THREE.BufferAttribute(decode(c.vertices, Float32Array), 3));
      g.setIndex(new THREE.BufferAttribute(decode(c.faces, Uint32Array), 1));
      g.computeVertexNormals();
      const mesh = new THREE.Mesh(g, new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.FrontSide }));
      mesh.userData = { live: key, key, revision: c.revision, rgb: decode(c.colors, Uint8Array) };
      this.paint(mesh);
      this.group.add(mesh);
      this.chunks.set(key, mesh);
    }
    this.seq = delta.seq;
    if (this.heat) this.paintAll();
    if (this.chunks.size && !this.framed && !this.view.mesh) { this.view.frameAll(); this.framed = true; }
    this.view.dirty = true;
  }

  // The device's view pyramid: apex at the camera centre, base FRUSTUM_DEPTH_M ahead.
  drawFrustum(status) {
    if (!status.pose || !status.K_depth || !status.depth_size) { this.frustum.visible = false; return; }
    const [fx, fy, cx, cy] = status.K_depth, [w, h] = status.depth_size, z = FRUSTUM_DEPTH_M;
    const cam = [[0, 0, 0], ...[[0, 0], [w, 0], [w, h], [0, h]].map(([u, v]) => [(u - cx) / fx * z, (v - cy) / fy * z, z])];
    const T = status.pose;  // camera-to-world, OpenCV axes, row-major 4x4
    const world = cam.map(([x, y, zz]) => [0, 1, 2].map((r) => T[r][0] * x + T[r][1] * y + T[r][2] * zz + T[r][3]));
    const lines = [[0, 1], [0, 2], [0, 3], [0, 4], [1, 2], [2, 3], [3, 4], [4, 1]];
    const pos = new Float32Array(lines.flatMap(([a, b]) => [...world[a], ...world[b]]));
    this.frustum.geometry.setAttribute('position', new THREE.BufferAttribute(pos, 3));
    this.frustum.geometry.computeBoundingSphere();
    this.frustum.visible = true;
    this.view.dirty = true;
  }
}
