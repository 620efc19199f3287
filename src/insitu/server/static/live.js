// A live session in the viewer: while a device streams into the space, the mesh grows chunk
// by chunk (GET .../live/mesh?since=SEQ, every 0.5 s) and the device's camera frustum moves
// (its newest pose and intrinsics). The same public API any client uses (docs/live-protocol.md).
import * as THREE from 'three';
import { api, path, ApiError } from './api.js';

const POLL_MS = 500;
const FRUSTUM_DEPTH_M = 0.4;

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
  }

  // Follow ``space``'s live session, if it has one (polls until it ends).
  watch(space) {
    this.stop();
    this.space = space;
    this.poll();
  }

  stop() {
    clearTimeout(this.timer);
    this.timer = null; this.space = null; this.status = null;
    this.reset();
    document.body.dataset.live = '';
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
      if (ended) document.body.dataset.live = '';
      if (status || ended) this.onStatus?.(status);
    } catch (e) {
      if (!(e instanceof ApiError) || e.status !== 404) console.warn('live view:', e.message);
    }
    if (space === this.space) this.timer = setTimeout(() => this.poll(), POLL_MS);
  }

  reset() {
    for (const m of this.chunks.values()) { this.group.remove(m); m.geometry.dispose(); }
    this.chunks.clear();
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
      g.setAttribute('color', new THREE.BufferAttribute(decode(c.colors, Uint8Array), 3, true));
      g.setIndex(new THREE.BufferAttribute(decode(c.faces, Uint32Array), 1));
      g.computeVertexNormals();
      const mesh = new THREE.Mesh(g, new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.FrontSide }));
      mesh.userData.live = key;
      this.group.add(mesh);
      this.chunks.set(key, mesh);
    }
    this.seq = delta.seq;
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
