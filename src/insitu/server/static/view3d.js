// The 3D view: one version's mesh (GLB with vertex colours), object picking by the objects'
// boxes, highlights, diff overlays, camera flights and WebXR immersive-ar.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

// The server's vertex colours are sRGB bytes: show them as they are.
THREE.ColorManagement.enabled = false;

const UP = { z: [0, 0, 1], y: [0, 1, 0], '-y': [0, -1, 0] };  // 'gravity': the version's own
export const COLORS = {
  hover: 0xffeb3b, selected: 0x00e5ff, unchanged: 0x43a047, moved: 0xfb8c00,
  missing: 0xff1744, new: 0x1e88e5, top: 0xff4081,
};

// An object record with its axis-aligned box as a THREE.Box3 and, when the server sent one,
// its box upright on gravity (centre, axes, size) as `upright`.
export function withBox(o) {
  const box3 = new THREE.Box3(new THREE.Vector3(...o.bbox_min), new THREE.Vector3(...o.bbox_max));
  const upright = o.box && {
    center: new THREE.Vector3(...o.box.center),
    axes: o.box.axes.map((a) => new THREE.Vector3(...a)),
    size: new THREE.Vector3(...o.box.size),
  };
  return { ...o, box3, upright };
}

// The lines of an object's box: upright on gravity when known, else axis-aligned.
function boxLines(o, color) {
  if (!o.upright) return new THREE.Box3Helper(o.box3, color);
  const { center, axes, size } = o.upright;
  const geom = new THREE.EdgesGeometry(new THREE.BoxGeometry(Math.max(size.x, 1e-3), Math.max(size.y, 1e-3), Math.max(size.z, 1e-3)));
  const lines = new THREE.LineSegments(geom, new THREE.LineBasicMaterial({ color }));
  lines.applyMatrix4(new THREE.Matrix4().makeBasis(...axes).setPosition(center));
  return lines;
}

// Whether world point p lies in the object's box grown by margin (metres).
function inBox(o, p, margin) {
  if (!o.upright) return o.box3.clone().expandByScalar(margin).containsPoint(p);
  const d = p.clone().sub(o.upright.center), half = o.upright.size.clone().multiplyScalar(0.5);
  return o.upright.axes.every((a, i) => Math.abs(d.dot(a)) <= half.getComponent(i) + margin);
}

export class View {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x1c2326);
    this.camera = new THREE.PerspectiveCamera(50, 1, 0.01, 500);
    this.camera.up.set(0, 0, 1);
    this.upAxis = 'gravity';
    this.gravity = null;  // the version's up (world), when it has one
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x888888, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 0.9);
    sun.position.set(3, 2, 5);
    this.scene.add(sun);
    this.world = new THREE.Group();      // mesh + overlays, in the space's world frame
    this.scene.add(this.world);
    this.overlays = new THREE.Group();   // diff markers
    this.marks = new THREE.Group();      // hover / selection
    this.tops = new THREE.Group();       // a search's best objects
    this.world.add(this.overlays, this.marks, this.tops);
    this.mesh = null;
    this.objects = [];
    this.hoverBox = null;
    this.loader = new GLTFLoader();
    this.raycaster = new THREE.Raycaster();
    this.makeControls();
    this.flight = null;
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
    this.renderer.setAnimationLoop((t) => this.frame(t));
  }

  makeControls() {
    this.controls?.dispose();
    this.controls = new OrbitControls(this.camera, this.canvas);
    this.controls.enableDamping = true;
    this.controls.screenSpacePanning = true;
    this.controls.addEventListener('change', () => { this.dirty = true; });
    this.dirty = true;
  }

  // The camera's up: 'gravity' (the version's estimated up) or a world axis.
  setUp(axis) {
    this.upAxis = axis;
    this.camera.up.set(...(axis === 'gravity' && this.gravity ? this.gravity : UP[axis] ?? UP.z)).normalize();
    const target = this.controls.target.clone();
    this.makeControls();
    this.controls.target.copy(target);
    if (this.mesh) this.frameAll();
  }

  // The version's up direction (world, or null); re-aims the camera if it is in use.
  setGravity(up) {
    const same = JSON.stringify(up) === JSON.stringify(this.gravity);
    this.gravity = up;
    if (!same && this.upAxis === 'gravity') this.setUp('gravity');
  }

  resize() {
    this.dirty = true;
    const { clientWidth: w, clientHeight: h } = this.canvas;
    if (!w || !h || this.renderer.xr.isPresenting) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  frame(t) {
    if (this.flight) {
      const f = this.flight, k = Math.min(1, (t - (f.t0 ??= t)) / f.ms);
      const e = k * k * (3 - 2 * k);
      this.camera.position.lerpVectors(f.fromPos, f.toPos, e);
      this.controls.target.lerpVectors(f.fromTarget, f.toTarget, e);
      if (k >= 1) this.flight = null;
    }
    const xr = this.renderer.xr.isPresenting;
    const moved = !xr && this.controls.update();
    // Drawn on demand (software GL and laptop batteries thank us), always in XR.
    if (xr || moved || this.dirty || this.flight) this.renderer.render(this.scene, this.camera);
    this.dirty = false;
  }

  // GLBs carry the rotation that stands them upright (+Y) on their node, for other glTF
  // viewers; here everything is drawn in the world frame (the camera's up is gravity).
  parse(buffer) {
    return new Promise((resolve, reject) =>
      this.loader.parse(buffer, '', (gltf) => {
        gltf.scene.traverse((o) => { if (o !== gltf.scene) { o.position.set(0, 0, 0); o.quaternion.identity(); o.scale.set(1, 1, 1); } });
        gltf.scene.updateMatrixWorld(true);
        resolve(gltf);
      }, (e) => reject(new Error(`bad GLB: ${e.message ?? e}`))));
  }

  // The version's mesh from GLB bytes; the camera is framed on the first mesh only.
  async setMesh(buffer, { frame = false } = {}) {
    const gltf = await this.parse(buffer);
    const group = gltf.scene;
    group.traverse((o) => {
      if (!o.isMesh) return;
      if (!o.geometry.attributes.normal) o.geometry.computeVertexNormals();
      const hasColor = !!o.geometry.attributes.color;
      // Back faces culled: from outside the room, walls and ceiling seen from behind vanish
      // (a dollhouse view) while the inside stays visible.
      o.material = new THREE.MeshLambertMaterial({ vertexColors: hasColor, color: hasColor ? 0xffffff : 0xb0bec5, side: THREE.FrontSide });
    });
    if (this.mesh) { this.world.remove(this.mesh); dispose(this.mesh); }
    this.mesh = group;
    this.world.add(group);
    if (frame || !this.framed) { this.frameAll(); this.framed = true; }
    this.dirty = true;
  }

  clearMesh() {
    if (this.mesh) { this.world.remove(this.mesh); dispose(this.mesh); this.mesh = null; }
    this.dirty = true;
  }

  box() { return new THREE.Box3().setFromObject(this.mesh ?? this.world); }

  frameAll() {
    const box = this.box();
    if (box.isEmpty()) return;
    const size = box.getSize(new THREE.Vector3()).length();
    const center = box.getCenter(new THREE.Vector3());
    const up = this.camera.up.clone();
    // From above and to one side, looking down into the room.
    const side = new THREE.Vector3(1, 0.6, 0).applyQuaternion(new THREE.Quaternion().setFromUnitVectors(new THREE.Vector3(0, 0, 1), up));
    const dir = up.clone().multiplyScalar(1.1).add(side.normalize()).normalize();
    this.camera.position.copy(center).addScaledVector(dir, size * 0.95);
    this.camera.near = size / 500; this.camera.far = size * 20;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(center);
    this.controls.update();
  }

  setObjects(objects) {
    this.objects = objects.map(withBox);
  }

  // The object under the pixel (client coords): the smallest box around the hit point,
  // things before walls and floors.
  pick(clientX, clientY) {
    if (!this.mesh) return null;
    const r = this.canvas.getBoundingClientRect();
    const ndc = new THREE.Vector2(((clientX - r.left) / r.width) * 2 - 1, -((clientY - r.top) / r.height) * 2 + 1);
    this.raycaster.setFromCamera(ndc, this.camera);
    const hit = this.raycaster.intersectObject(this.mesh, true)[0];
    if (!hit) return null;
    const p = hit.point;
    const margin = this.box().getSize(new THREE.Vector3()).length() * 0.004;
    let best = null, bestScore = Infinity;
    for (const o of this.objects) {
      if (!inBox(o, p, margin)) continue;
      const s = o.upright?.size ?? o.box3.getSize(new THREE.Vector3());
      const score = (o.stuff ? 1e6 : 0) + s.x * s.y * s.z;
      if (score < bestScore) { best = o; bestScore = score; }
    }
    return best;
  }

  hover(obj) {
    this.dirty = true;
    if (this.hoverBox) { this.marks.remove(this.hoverBox); this.hoverBox = null; }
    if (obj) { this.hoverBox = boxLines(obj, COLORS.hover); this.marks.add(this.hoverBox); }
  }

  // Selection: a box per object plus its own faces drawn over the mesh (from objectMeshes).
  // A newer call (or a version switch) supersedes one still fetching its meshes.
  async select(objs, objectMesh) {
    const turn = this.selectTurn = (this.selectTurn ?? 0) + 1;
    this.clear(this.marks, this.hoverBox);
    for (const o of objs) {
      this.marks.add(boxLines(o, COLORS.selected));
      try {
        const m = await this.parse(await objectMesh(o.key));
        if (turn !== this.selectTurn) return;
        m.scene.traverse((c) => {
          if (c.isMesh) c.material = new THREE.MeshBasicMaterial({ color: COLORS.selected, transparent: true, opacity: 0.45, depthTest: true, polygonOffset: true, polygonOffsetFactor: -2, polygonOffsetUnits: -2 });
        });
        m.scene.userData.key = o.key;
        this.marks.add(m.scene);
        this.dirty = true;
      } catch { /* the box is enough (e.g. too small to mesh) */ }
    }
  }

  clear(group, keep) {
    this.dirty = true;
    for (const c of [...group.children]) if (c !== keep) { group.remove(c); dispose(c); }
  }

  flyTo(obj) {
    const center = obj.box3.getCenter(new THREE.Vector3());
    const size = Math.max(obj.box3.getSize(new THREE.Vector3()).length(), 0.3);
    const dir = this.camera.position.clone().sub(this.controls.target).normalize();
    this.flight = {
      ms: 700, fromPos: this.camera.position.clone(), fromTarget: this.controls.target.clone(),
      toTarget: center, toPos: center.clone().addScaledVector(dir, size * 2.2 + 0.5),
    };
  }

  // A search's best objects: their boxes outlined, their rank on a tag above each.
  outlineTop(objs) {
    this.clear(this.tops);
    const up = this.camera.up.clone();
    objs.forEach((o, i) => {
      this.tops.add(boxLines(o, COLORS.top));
      const tag = rankTag(String(i + 1));
      const top = o.upright ? o.upright.center.clone().addScaledVector(o.upright.axes[2], o.upright.size.z / 2)
        : o.box3.getCenter(new THREE.Vector3()).addScaledVector(up, Math.abs(o.box3.getSize(new THREE.Vector3()).dot(up)) / 2);
      tag.position.copy(top).addScaledVector(up, 0.12);
      this.tops.add(tag);
    });
  }

  // Diff overlays -------------------------------------------------------------------------
  clearOverlays() { this.clear(this.overlays); }

  addBox(box3, color) { this.overlays.add(new THREE.Box3Helper(box3, color)); this.dirty = true; }

  // A hollow contour (feature edges) of a mesh given as GLB bytes, e.g. a missing object at
  // its old place.
  async addContour(buffer, color) {
    const gltf = await this.parse(buffer);
    gltf.scene.updateMatrixWorld(true);
    gltf.scene.traverse((c) => {
      if (!c.isMesh) return;
      const edges = new THREE.LineSegments(new THREE.EdgesGeometry(c.geometry, 35), new THREE.LineBasicMaterial({ color, depthTest: false, transparent: true }));
      edges.applyMatrix4(c.matrixWorld);
      edges.renderOrder = 10;
      this.overlays.add(edges);
      this.dirty = true;
    });
  }

  addArrow(from, to, color) {
    const a = new THREE.Vector3(...from), b = new THREE.Vector3(...to);
    const len = a.distanceTo(b);
    if (len < 1e-3) return;
    this.dirty = true;
    this.overlays.add(new THREE.ArrowHelper(b.clone().sub(a).normalize(), a, len, color, Math.min(0.15, len / 3), Math.min(0.08, len / 5)));
  }

  addPin(obj, color) {
    const top = new THREE.Vector3(...obj.centroid);
    const up = this.camera.up.clone();
    const h = obj.box3.getSize(new THREE.Vector3()).dot(up);
    top.addScaledVector(up, Math.abs(h) / 2 + 0.25);
    const cone = new THREE.Mesh(new THREE.ConeGeometry(0.06, 0.18, 12), new THREE.MeshBasicMaterial({ color }));
    cone.quaternion.setFromUnitVectors(new THREE.Vector3(0, 1, 0), up.clone().negate());  // tip down
    cone.position.copy(top);
    this.overlays.add(cone);
    this.dirty = true;
    this.addBox(obj.box3, color);
  }

  // Screen position (client px) of a world point, for tests and tooltips.
  toScreen(xyz) {
    const v = new THREE.Vector3(...xyz).project(this.camera);
    const r = this.canvas.getBoundingClientRect();
    return { x: r.left + (v.x + 1) / 2 * r.width, y: r.top + (1 - v.y) / 2 * r.height };
  }

  // WebXR ----------------------------------------------------------------------------------
  static async arSupported() {
    try { return !!navigator.xr && await navigator.xr.isSessionSupported('immersive-ar'); } catch { return false; }
  }

  // The twin as a 1 m tabletop model 1 m ahead, y up (the XR frame), passthrough behind.
  async enterAR() {
    const session = await navigator.xr.requestSession('immersive-ar', { optionalFeatures: ['local-floor'] });
    const box = this.box(), size = box.getSize(new THREE.Vector3()), center = box.getCenter(new THREE.Vector3());
    const saved = { bg: this.scene.background, pos: this.world.position.clone(), quat: this.world.quaternion.clone(), scale: this.world.scale.clone() };
    const s = 1 / Math.max(size.x, size.y, size.z, 1e-3);
    this.world.quaternion.setFromUnitVectors(this.camera.up.clone(), new THREE.Vector3(0, 1, 0));
    this.world.scale.setScalar(s);
    this.world.position.copy(center.clone().applyQuaternion(this.world.quaternion).multiplyScalar(-s)).add(new THREE.Vector3(0, 0.9, -1));
    this.scene.background = null;
    this.renderer.xr.enabled = true;
    this.renderer.xr.setReferenceSpaceType('local-floor');
    session.addEventListener('end', () => {
      this.renderer.xr.enabled = false;
      this.scene.background = saved.bg;
      this.world.position.copy(saved.pos); this.world.quaternion.copy(saved.quat); this.world.scale.copy(saved.scale);
      this.resize();
    });
    await this.renderer.xr.setSession(session);
  }
}

// A screen-facing tag with a short text (a rank), drawn over everything.
function rankTag(text) {
  const c = document.createElement('canvas');
  c.width = c.height = 64;
  const g = c.getContext('2d');
  g.fillStyle = '#ff4081'; g.beginPath(); g.arc(32, 32, 30, 0, 2 * Math.PI); g.fill();
  g.fillStyle = '#fff'; g.font = 'bold 38px system-ui, sans-serif'; g.textAlign = 'center'; g.textBaseline = 'middle';
  g.fillText(text, 32, 34);
  const sprite = new THREE.Sprite(new THREE.SpriteMaterial({ map: new THREE.CanvasTexture(c), depthTest: false, sizeAttenuation: false }));
  sprite.scale.setScalar(0.05);
  sprite.renderOrder = 20;
  return sprite;
}

function dispose(obj) {
  obj.traverse?.((c) => {
    c.geometry?.dispose();
    for (const m of [].concat(c.material ?? [])) { m.map?.dispose(); m.dispose(); }
  });
}
