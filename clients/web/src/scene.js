// The 3D view: the crowd as stick figures on a floor, each character's name (labels that
// never overlap: nearer ones win, the others hide) and its emotion (a ring on the floor and
// a small pin above the head, coloured by its point on the activation-evaluation disc), an
// orbit camera framed on the crowd (reset, follow the selected character), picking a
// character by clicking it, and a floor point by clicking the floor (placing a new one).
//
// Level of detail: the NEAR_MAX characters nearest the camera (within NEAR_DISTANCE) are
// drawn in full (a cylinder per bone, a sphere per joint, a head, the pin); the others as
// lines for bones and a low-polygon head; characters outside the view not at all. Every
// kind of part is one instanced draw call for the whole crowd.

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { LABEL_MAX, declutter } from "./labels.js";

const PALETTE = [0x4f86c6, 0x6fb07f, 0xc98b5a, 0x9a7fc4, 0x5fb3b3, 0xc46f8c, 0x8c9a5b, 0x7b8fa8];
const SELECTED = 0xffb347;
const UP = new THREE.Vector3(0, 1, 0);
/** Characters drawn in full detail at most, and the distance (metres) up to which they are. */
export const NEAR_MAX = 40;
export const NEAR_DISTANCE = 16;
/** The distance (metres) beyond which no label is shown (but the selected character's). */
export const LABEL_DISTANCE = 150;
/** The emotion ring's outer radius, metres. */
export const RING_RADIUS = 0.4;
const FLOOR_RADIUS = 60;

/**
 * Colour of an emotion (evaluation e, activation a in the unit disc): the hue follows the
 * angle (happy/excited yellow, angry/afraid red, sad/bored blue, calm/content green), the
 * saturation the distance from the neutral centre (grey).
 */
export function emotionColor(e, a, target = new THREE.Color()) {
  const r = Math.min(1, Math.hypot(e, a));
  let deg = (Math.atan2(a, e) * 180) / Math.PI;
  if (deg < 0) deg += 360;
  // angle on the disc -> hue, piecewise linear through the four quadrants' centres
  const keys = [[0, 90], [45, 50], [135, 0], [225, 225], [315, 130], [360, 90]];
  let hue = 90;
  for (let i = 1; i < keys.length; i++) {
    if (deg <= keys[i][0]) {
      const [d0, h0] = keys[i - 1];
      const [d1, h1raw] = keys[i];
      let h1 = h1raw;
      if (Math.abs(h1 - h0) > 180) h1 += h1 < h0 ? 360 : -360;
      hue = (h0 + ((deg - d0) / (d1 - d0)) * (h1 - h0) + 360) % 360;
      break;
    }
  }
  return target.setHSL(hue / 360, 0.15 + 0.8 * r, 0.55);
}

/** Whether WebGL runs on a CPU rasterizer (its renderer string names one). */
function softwareRenderer() {
  try {
    const gl = document.createElement("canvas").getContext("webgl2");
    if (!gl) return false;
    const ext = gl.getExtension("WEBGL_debug_renderer_info");
    const name = String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    gl.getExtension("WEBGL_lose_context")?.loseContext();
    return /swiftshader|llvmpipe|software|softpipe/i.test(name);
  } catch {
    return false;
  }
}

/** World rotation (x, y, z, w) of joint `jt` of character `i` (walks up the parents). */
function worldRotation(parents, rotations, J, i, jt, out) {
  out.set(0, 0, 0, 1);
  const q = new THREE.Quaternion();
  for (let j = jt; j >= 0; j = parents[j]) {
    const o = (i * J + j) * 4;
    q.set(rotations[o], rotations[o + 1], rotations[o + 2], rotations[o + 3]);
    out.premultiply(q);
  }
  return out;
}

export class CrowdView {
  /** @param {HTMLElement} container @param {HTMLElement} labels */
  constructor(container, labels) {
    this.container = container;
    this.labelLayer = labels;
    // Software GL (SwiftShader, llvmpipe: headless browsers, VMs without a GPU) renders
    // every pixel on the CPU: no multisampling and one pixel per CSS pixel there.
    this.software = softwareRenderer();
    this.renderer = new THREE.WebGLRenderer({ antialias: !this.software });
    this.renderer.setPixelRatio(this.software ? 1 : Math.min(2, window.devicePixelRatio || 1));
    this.renderer.outputColorSpace = THREE.SRGBColorSpace;
    container.insertBefore(this.renderer.domElement, container.firstChild);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x1d2228);
    this.scene.fog = new THREE.Fog(0x1d2228, 30, 90);
    this.camera = new THREE.PerspectiveCamera(45, 1, 0.05, 300);
    this.camera.position.set(0, 3.3, 8.2);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.target.set(0, 0.9, 0);
    this.controls.enableDamping = true;
    this.controls.maxPolarAngle = Math.PI * 0.495;
    this.controls.maxDistance = 150;
    this.controls.update();

    this.scene.add(new THREE.HemisphereLight(0xdfe8ff, 0x3a3328, 1.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(4, 8, 6);
    this.scene.add(sun);
    const floor = new THREE.Mesh(
      new THREE.CircleGeometry(FLOOR_RADIUS, 64).rotateX(-Math.PI / 2),
      new THREE.MeshStandardMaterial({ color: 0x3b4149, roughness: 0.95 }),
    );
    this.scene.add(floor);
    const grid = new THREE.GridHelper(2 * FLOOR_RADIUS, 2 * FLOOR_RADIUS, 0x5a636e, 0x474e57);
    grid.position.y = 0.002;
    this.scene.add(grid);
    this.ghost = this._makeGhost();
    this.scene.add(this.ghost);

    this.schema = null;
    this.count = 0;
    this.capacity = 0;
    this.ids = [];
    this.names = new Map();
    this.emotions = new Map();
    this.selected = null;
    this.follow = false;
    this.labels = new Map();
    this.onPick = null;
    /** When set, a click on the floor calls it with {x, z} instead of picking. */
    this.onFloorClick = null;
    this.onFloorMove = null;
    this.lod = { near: 0, far: 0, hidden: 0 };
    this.fitted = false;
    this._frame = null;
    this._dirty = false;
    this._lastCam = new Float64Array(16);
    this._m = new THREE.Matrix4();
    this._q = new THREE.Quaternion();
    this._v = new THREE.Vector3();
    this._w = new THREE.Vector3();
    this._s = new THREE.Vector3();
    this._c = new THREE.Color();
    this._ray = new THREE.Raycaster();
    this._frustum = new THREE.Frustum();
    this._sphere = new THREE.Sphere();
    this._plane = new THREE.Plane(UP, 0);

    const dom = this.renderer.domElement;
    let down = null;
    dom.addEventListener("pointerdown", (e) => (down = [e.clientX, e.clientY]));
    dom.addEventListener("pointerup", (e) => {
      if (down && Math.hypot(e.clientX - down[0], e.clientY - down[1]) < 5) {
        if (this.onFloorClick) {
          const p = this.floorAt(e.clientX, e.clientY);
          if (p) this.onFloorClick(p);
        } else this._pick(e);
      }
      down = null;
    });
    dom.addEventListener("pointermove", (e) => {
      if (this.onFloorMove) this.onFloorMove(this.floorAt(e.clientX, e.clientY));
    });
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  resize() {
    const w = this.container.clientWidth || 1;
    const h = this.container.clientHeight || 1;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this._dirty = true;
  }

  /** The skeleton of the schema message: which segments make a stick figure. */
  setSchema(schema) {
    this.schema = schema;
    const parents = schema.parents;
    const names = schema.joints;
    this.head = names.indexOf("skullbase");
    this.bones = []; // [from, to]: joint indices, or J + leaf for bone tips
    const J = parents.length;
    for (let j = 1; j < J; j++) this.bones.push([parents[j], j]);
    this.tipJoints = [];
    schema.end_offsets.forEach((o, j) => {
      if ((o[0] || o[1] || o[2]) && j !== this.head) {
        this.tipJoints.push(j);
        this.bones.push([j, J + j]);
      }
    });
    this.radius = this.bones.map(([, b]) => {
      const n = names[b % J] || "";
      if (/hip|knee|shoulder|elbow/.test(n)) return 0.032;
      if (/vl|vt|vc|skull/.test(n)) return 0.04;
      return 0.024;
    });
    this._allocateNear();
    this._allocate(Math.max(16, this.capacity));
  }

  _meshes() {
    return [this.boneMesh, this.jointMesh, this.headMesh, this.markerMesh, this.ringMesh, this.farHeadMesh];
  }

  _instanced(geometry, material, count) {
    const m = new THREE.InstancedMesh(geometry, material, count);
    m.count = 0;
    m.frustumCulled = false;
    m.instanceMatrix.setUsage(THREE.DynamicDrawUsage);
    m.setColorAt(0, this._c.set(0xffffff));
    this.scene.add(m);
    return m;
  }

  /** The full-detail meshes, for NEAR_MAX characters. */
  _allocateNear() {
    for (const m of [this.boneMesh, this.jointMesh, this.headMesh, this.markerMesh]) {
      if (m) {
        this.scene.remove(m);
        m.dispose();
      }
    }
    const B = this.bones.length;
    const J = this.schema.parents.length;
    const mat = () => new THREE.MeshStandardMaterial({ roughness: 0.55, metalness: 0.05 });
    this.boneMesh = this._instanced(new THREE.CylinderGeometry(1, 1, 1, 10), mat(), NEAR_MAX * B);
    this.jointMesh = this._instanced(new THREE.SphereGeometry(1, 12, 8), mat(), NEAR_MAX * J);
    this.headMesh = this._instanced(new THREE.SphereGeometry(1, 20, 14), mat(), NEAR_MAX);
    // the emotion pin: a small cone pointing down at the head (not a ball: that read as a
    // second head)
    this.markerMesh = this._instanced(
      new THREE.ConeGeometry(0.045, 0.11, 12).rotateX(Math.PI),
      new THREE.MeshStandardMaterial({ emissive: 0xffffff, emissiveIntensity: 0.3, roughness: 0.4 }),
      NEAR_MAX,
    );
    this.nearIds = new Array(NEAR_MAX).fill(null);
  }

  /** The per-character meshes (rings, far heads and lines) for `capacity` characters. */
  _allocate(capacity) {
    for (const m of [this.ringMesh, this.farHeadMesh, this.lines]) {
      if (m) {
        this.scene.remove(m);
        m.dispose?.();
        m.geometry?.dispose();
      }
    }
    this.capacity = capacity;
    const J = this.schema.parents.length;
    this.ringMesh = this._instanced(
      new THREE.RingGeometry(RING_RADIUS - 0.12, RING_RADIUS, 40).rotateX(-Math.PI / 2),
      new THREE.MeshBasicMaterial({ transparent: true, opacity: 0.8, depthWrite: false }),
      capacity,
    );
    this.farHeadMesh = this._instanced(
      new THREE.IcosahedronGeometry(1, 1),
      new THREE.MeshStandardMaterial({ roughness: 0.6 }),
      capacity,
    );
    const segs = (J - 1) * 2;
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(new Float32Array(capacity * segs * 3), 3).setUsage(THREE.DynamicDrawUsage));
    g.setAttribute("color", new THREE.BufferAttribute(new Float32Array(capacity * segs * 3), 3).setUsage(THREE.DynamicDrawUsage));
    g.setDrawRange(0, 0);
    this.lines = new THREE.LineSegments(g, new THREE.LineBasicMaterial({ vertexColors: true }));
    this.lines.frustumCulled = false;
    this.scene.add(this.lines);
    this.farIds = new Array(capacity).fill(null);
    this.tops = new Float32Array(capacity * 3);
    this.roots = new Float32Array(capacity * 3);
  }

  setNames(entries) {
    this.names = new Map(entries.map((c) => [c.id, c.name]));
  }

  setEmotion(id, evaluation, activation) {
    this.emotions.set(id, [evaluation, activation]);
    this._dirty = true;
  }

  select(id) {
    this.selected = id;
    this._dirty = true;
  }

  /** Show one frame: `ids` (N), `positions` (N * J * 3) world joint positions. */
  update(frame, ids, positions) {
    if (!this.schema) return;
    const n = frame.count;
    if (n > this.capacity) this._allocate(Math.max(n, 2 * this.capacity));
    this._frame = frame;
    this.positions = positions;
    this.ids = ids;
    this.count = n;
    const J = this.schema.parents.length;
    const h = this.head;
    for (let i = 0; i < n; i++) {
      const o = i * J * 3;
      this.roots[i * 3] = positions[o];
      this.roots[i * 3 + 1] = positions[o + 1];
      this.roots[i * 3 + 2] = positions[o + 2];
      const k = (i * J + h) * 3;
      this.tops[i * 3] = positions[k];
      this.tops[i * 3 + 1] = positions[k + 1] + 0.3;
      this.tops[i * 3 + 2] = positions[k + 2];
    }
    if (!this.fitted && n > 0) this.fit();
    this._dirty = true;
  }

  _cameraMoved() {
    const e = this.camera.matrixWorld.elements;
    let moved = false;
    for (let i = 0; i < 16; i++) {
      if (e[i] !== this._lastCam[i]) {
        moved = true;
        this._lastCam[i] = e[i];
      }
    }
    return moved;
  }

  /** Sort the characters into full detail, lines and hidden, and fill the meshes. */
  _build() {
    const frame = this._frame;
    const n = this.count;
    const J = this.schema.parents.length;
    const B = this.bones.length;
    const positions = this.positions;
    const cam = this.camera.position;
    this.camera.updateMatrixWorld();
    this._frustum.setFromProjectionMatrix(
      this._m.multiplyMatrices(this.camera.projectionMatrix, this.camera.matrixWorldInverse),
    );
    // visible characters and their distances
    const vis = [];
    const dist = this._dist && this._dist.length >= n ? this._dist : (this._dist = new Float32Array(this.capacity));
    for (let i = 0; i < n; i++) {
      if (!frame.valid[i] || !this.ids[i]) continue;
      const x = this.roots[i * 3], z = this.roots[i * 3 + 2];
      this._sphere.center.set(x, 0.9, z);
      this._sphere.radius = 1.1;
      if (!this._frustum.intersectsSphere(this._sphere)) continue;
      dist[i] = Math.hypot(x - cam.x, 0.9 - cam.y, z - cam.z);
      vis.push(i);
    }
    vis.sort((a, b) => dist[a] - dist[b]);
    this.visible = vis;
    const near = [];
    const far = [];
    const sel = vis.find((i) => this.ids[i] === this.selected);
    if (sel !== undefined) near.push(sel);
    for (const i of vis) {
      if (i === sel) continue;
      if (near.length < NEAR_MAX && dist[i] <= NEAR_DISTANCE) near.push(i);
      else far.push(i);
    }
    this.lod = { near: near.length, far: far.length, hidden: n - vis.length };

    // full detail
    const wq = new THREE.Quaternion();
    const ends = this.schema.end_offsets;
    const a = new THREE.Vector3(), b = new THREE.Vector3(), top = new THREE.Vector3();
    const tipCache = new Map();
    const pos = (i, k, out) => {
      if (k < J) return out.set(positions[(i * J + k) * 3], positions[(i * J + k) * 3 + 1], positions[(i * J + k) * 3 + 2]);
      const j = k - J;
      let tip = tipCache.get(j);
      if (!tip) {
        worldRotation(this.schema.parents, frame.rotations, J, i, j, wq);
        tip = new THREE.Vector3(ends[j][0], ends[j][1], ends[j][2]).applyQuaternion(wq);
        tipCache.set(j, tip);
      }
      return out.set(positions[(i * J + j) * 3], positions[(i * J + j) * 3 + 1], positions[(i * J + j) * 3 + 2]).add(tip);
    };
    const selColor = new THREE.Color(SELECTED);
    const ec = new THREE.Color();
    near.forEach((i, slot) => {
      tipCache.clear();
      const id = this.ids[i];
      this.nearIds[slot] = id;
      const base = this._c.set(PALETTE[i % PALETTE.length]);
      if (id === this.selected) base.lerp(selColor, 0.75);
      for (let k = 0; k < B; k++) {
        const [f, t] = this.bones[k];
        pos(i, f, a);
        pos(i, t, b);
        const len = a.distanceTo(b);
        const r = this.radius[k];
        this._v.subVectors(b, a).normalize();
        this._q.setFromUnitVectors(UP, this._v);
        this._m.compose(this._w.addVectors(a, b).multiplyScalar(0.5), this._q, this._s.set(r, len, r));
        this.boneMesh.setMatrixAt(slot * B + k, this._m);
        this.boneMesh.setColorAt(slot * B + k, base);
      }
      const jointColor = base.clone().multiplyScalar(0.8);
      for (let j = 0; j < J; j++) {
        pos(i, j, a);
        const r = j === 0 ? 0.05 : 0.034;
        this._m.compose(a, this._q.identity(), this._s.set(r, r, r));
        this.jointMesh.setMatrixAt(slot * J + j, this._m);
        this.jointMesh.setColorAt(slot * J + j, jointColor);
      }
      // the head: a ball on the skull base, along the head's bone tip
      pos(i, this.head, a);
      pos(i, J + this.head, b);
      this._w.lerpVectors(a, b, 0.5);
      this._m.compose(this._w, this._q.identity(), this._s.setScalar(0.105));
      this.headMesh.setMatrixAt(slot, this._m);
      this.headMesh.setColorAt(slot, base);
      top.copy(b).add(this._v.set(0, 0.2, 0));
      this.tops[i * 3] = top.x; this.tops[i * 3 + 1] = top.y + 0.05; this.tops[i * 3 + 2] = top.z;
      const [e, act] = this.emotions.get(id) || [0, 0];
      emotionColor(e, act, ec);
      this._m.compose(top, this._q.identity(), this._s.setScalar(1));
      this.markerMesh.setMatrixAt(slot, this._m);
      this.markerMesh.setColorAt(slot, ec);
    });
    for (let s = near.length; s < NEAR_MAX; s++) this.nearIds[s] = null;

    // lines and low-polygon heads
    const lp = this.lines.geometry.attributes.position.array;
    const lc = this.lines.geometry.attributes.color.array;
    const parents = this.schema.parents;
    const segs = (J - 1) * 2;
    far.forEach((i, slot) => {
      const id = this.ids[i];
      this.farIds[slot] = id;
      const c = this._c.set(PALETTE[i % PALETTE.length]);
      let o = slot * segs * 3;
      for (let j = 1; j < J; j++) {
        const p = (i * J + parents[j]) * 3, q = (i * J + j) * 3;
        lp[o] = positions[p]; lp[o + 1] = positions[p + 1]; lp[o + 2] = positions[p + 2];
        lp[o + 3] = positions[q]; lp[o + 4] = positions[q + 1]; lp[o + 5] = positions[q + 2];
        lc[o] = lc[o + 3] = c.r; lc[o + 1] = lc[o + 4] = c.g; lc[o + 2] = lc[o + 5] = c.b;
        o += 6;
      }
      const hq = (i * J + this.head) * 3;
      this._m.compose(this._w.set(positions[hq], positions[hq + 1] + 0.1, positions[hq + 2]), this._q.identity(), this._s.setScalar(0.1));
      this.farHeadMesh.setMatrixAt(slot, this._m);
      this.farHeadMesh.setColorAt(slot, c);
    });
    this.lines.geometry.setDrawRange(0, far.length * segs);
    this.lines.geometry.attributes.position.needsUpdate = true;
    this.lines.geometry.attributes.color.needsUpdate = true;

    // emotion rings of everyone visible
    const white = new THREE.Color(0xffffff);
    vis.forEach((i, slot) => {
      const id = this.ids[i];
      const sel = id === this.selected;
      const [e, act] = this.emotions.get(id) || [0, 0];
      emotionColor(e, act, ec);
      this._m.compose(this._w.set(this.roots[i * 3], 0.004, this.roots[i * 3 + 2]), this._q.identity(), this._s.setScalar(sel ? 1.25 : 1));
      this.ringMesh.setMatrixAt(slot, this._m);
      this.ringMesh.setColorAt(slot, sel ? ec.lerp(white, 0.35) : ec);
    });
    const counts = [
      [this.boneMesh, near.length * B], [this.jointMesh, near.length * J], [this.headMesh, near.length],
      [this.markerMesh, near.length], [this.farHeadMesh, far.length], [this.ringMesh, vis.length],
    ];
    for (const [m, c] of counts) {
      m.count = c;
      m.boundingSphere = null; // recomputed by the next raycast (picking)
      m.boundingBox = null;
      m.instanceMatrix.needsUpdate = true;
      if (m.instanceColor) m.instanceColor.needsUpdate = true;
    }
  }

  // ------------------------------------------------------------------ camera
  /** The floor bounds of the crowd: [minX, minZ, maxX, maxZ] (null when empty). */
  bounds() {
    if (!this.count) return null;
    let x0 = Infinity, z0 = Infinity, x1 = -Infinity, z1 = -Infinity;
    for (let i = 0; i < this.count; i++) {
      if (!this._frame.valid[i]) continue;
      const x = this.roots[i * 3], z = this.roots[i * 3 + 2];
      x0 = Math.min(x0, x); x1 = Math.max(x1, x); z0 = Math.min(z0, z); z1 = Math.max(z1, z);
    }
    return Number.isFinite(x0) ? [x0, z0, x1, z1] : null;
  }

  /**
   * Frame the whole crowd: the camera looks at its centre from the default direction, as
   * close as it can with every ring and head inside the view (with a margin).
   */
  fit() {
    const bb = this.bounds();
    this.fitted = true;
    if (!bb) return;
    const m = RING_RADIUS + 0.25;
    const [x0, z0, x1, z1] = [bb[0] - m, bb[1] - m, bb[2] + m, bb[3] + m];
    const target = new THREE.Vector3((x0 + x1) / 2, 0.9, (z0 + z1) / 2);
    const dir = new THREE.Vector3(0, 2.4, 8.2).normalize();
    const corners = [];
    for (const x of [x0, x1]) for (const y of [0, 2.0]) for (const z of [z0, z1]) corners.push(new THREE.Vector3(x, y, z));
    const cam = this.camera.clone();
    const inside = (d) => {
      cam.position.copy(target).addScaledVector(dir, d);
      cam.lookAt(target);
      cam.updateMatrixWorld();
      for (const c of corners) {
        const p = c.clone().project(cam);
        if (p.z > 1 || Math.abs(p.x) > 0.9 || Math.abs(p.y) > 0.86) return false;
      }
      return true;
    };
    let lo = 2.5, hi = 300;
    if (inside(lo)) hi = lo;
    for (let k = 0; k < 40 && hi - lo > 0.01; k++) {
      const mid = (lo + hi) / 2;
      if (inside(mid)) hi = mid;
      else lo = mid;
    }
    this.controls.target.copy(target);
    const d = Math.max(hi, 3.5);
    this.camera.position.copy(target).addScaledVector(dir, d);
    // the fog begins behind the crowd's centre and hides the floor's edge
    this.scene.fog.near = Math.max(20, 1.2 * d);
    this.scene.fog.far = Math.max(70, 3 * d);
    this.camera.lookAt(target);
    this.controls.update();
    this._dirty = true;
  }

  /** Root position {x, y, z} of a character (null if not in the last frame). */
  rootOf(id) {
    const i = this.ids.indexOf(id);
    if (i < 0) return null;
    return { x: this.roots[i * 3], y: this.roots[i * 3 + 1], z: this.roots[i * 3 + 2] };
  }

  _follow() {
    if (!this.follow || !this.selected) return;
    const r = this.rootOf(this.selected);
    if (!r) return;
    const t = this.controls.target;
    const dx = (r.x - t.x) * 0.15, dz = (r.z - t.z) * 0.15;
    if (Math.abs(dx) + Math.abs(dz) < 1e-5) return;
    t.x += dx; t.z += dz;
    this.camera.position.x += dx;
    this.camera.position.z += dz;
  }

  // ------------------------------------------------------------------ picking
  /** The floor point (metres) under a screen point (client pixels), or null. */
  floorAt(clientX, clientY) {
    const r = this.renderer.domElement.getBoundingClientRect();
    const p = new THREE.Vector2(((clientX - r.left) / r.width) * 2 - 1, -((clientY - r.top) / r.height) * 2 + 1);
    this._ray.setFromCamera(p, this.camera);
    const hit = this._ray.ray.intersectPlane(this._plane, new THREE.Vector3());
    if (!hit || Math.hypot(hit.x, hit.z) > FLOOR_RADIUS) return null;
    return { x: hit.x, z: hit.z };
  }

  /** Client pixel position of a floor point (metres). */
  screenOfFloor(x, z) {
    this._v.set(x, 0, z).project(this.camera);
    const r = this.renderer.domElement.getBoundingClientRect();
    return { x: r.left + ((this._v.x + 1) / 2) * r.width, y: r.top + ((1 - this._v.y) / 2) * r.height };
  }

  /** Show a ghost ring with a heading arrow at {x, z, heading} (null hides it). */
  setGhost(g) {
    this.ghost.visible = !!g;
    if (g) {
      this.ghost.position.set(g.x, 0.006, g.z);
      this.ghost.rotation.y = g.heading || 0;
    }
  }

  _makeGhost() {
    const group = new THREE.Group();
    const mat = new THREE.MeshBasicMaterial({ color: 0xffffff, transparent: true, opacity: 0.75, depthWrite: false });
    group.add(new THREE.Mesh(new THREE.RingGeometry(RING_RADIUS - 0.05, RING_RADIUS, 40).rotateX(-Math.PI / 2), mat));
    const arrow = new THREE.Shape();
    arrow.moveTo(-0.1, 0.15); arrow.lineTo(0.1, 0.15); arrow.lineTo(0, 0.62); arrow.closePath();
    // heading 0 faces +Z: the arrow points along +Z before the group turns
    group.add(new THREE.Mesh(new THREE.ShapeGeometry(arrow).rotateX(Math.PI / 2), mat));
    group.visible = false;
    return group;
  }

  /** Screen position (client pixels) of a character's chest, for clicking it. */
  screenOf(id) {
    const i = this.ids.indexOf(id);
    if (i < 0) return null;
    const J = this.schema.parents.length;
    const k = (i * J + 12) * 3; // a thoracic vertebra
    this._v.set(this.positions[k], this.positions[k + 1], this.positions[k + 2]).project(this.camera);
    const r = this.renderer.domElement.getBoundingClientRect();
    return { x: r.left + ((this._v.x + 1) / 2) * r.width, y: r.top + ((1 - this._v.y) / 2) * r.height, z: this._v.z };
  }

  /** Client-pixel boxes of every character's emotion ring: [{id, left, top, right, bottom}]. */
  ringBoxes() {
    const out = [];
    const r = this.renderer.domElement.getBoundingClientRect();
    for (let i = 0; i < this.count; i++) {
      let l = Infinity, t = Infinity, rr = -Infinity, b = -Infinity;
      for (let k = 0; k < 16; k++) {
        const a = (k / 16) * 2 * Math.PI;
        this._v.set(this.roots[i * 3] + RING_RADIUS * Math.cos(a), 0, this.roots[i * 3 + 2] + RING_RADIUS * Math.sin(a)).project(this.camera);
        const x = r.left + ((this._v.x + 1) / 2) * r.width, y = r.top + ((1 - this._v.y) / 2) * r.height;
        l = Math.min(l, x); rr = Math.max(rr, x); t = Math.min(t, y); b = Math.max(b, y);
      }
      out.push({ id: this.ids[i], left: l, top: t, right: rr, bottom: b });
    }
    return out;
  }

  _pick(e) {
    const r = this.renderer.domElement.getBoundingClientRect();
    const p = new THREE.Vector2(((e.clientX - r.left) / r.width) * 2 - 1, -((e.clientY - r.top) / r.height) * 2 + 1);
    this._ray.setFromCamera(p, this.camera);
    const hits = this._ray.intersectObjects([this.headMesh, this.boneMesh, this.jointMesh], false);
    let id = null;
    if (hits.length) {
      const h = hits[0];
      const per = h.object === this.boneMesh ? this.bones.length : h.object === this.jointMesh ? this.schema.parents.length : 1;
      id = this.nearIds[Math.floor(h.instanceId / per)] ?? null;
    }
    if (!id) id = this._pickFar(e.clientX - r.left, e.clientY - r.top, r);
    if (id && this.onPick) this.onPick(id);
  }

  /** The character drawn as lines nearest a canvas point (within its figure's column). */
  _pickFar(px, py, r) {
    let best = null, bestD = Infinity;
    const J = this.schema.parents.length;
    for (let s = 0; s < this.lod.far; s++) {
      const id = this.farIds[s];
      const i = this.ids.indexOf(id);
      if (i < 0) continue;
      this._v.set(this.roots[i * 3], 0, this.roots[i * 3 + 2]).project(this.camera);
      const fx = ((this._v.x + 1) / 2) * r.width, fy = ((1 - this._v.y) / 2) * r.height;
      const k = (i * J + this.head) * 3;
      this._v.set(this.positions[k], this.positions[k + 1] + 0.1, this.positions[k + 2]).project(this.camera);
      const hx = ((this._v.x + 1) / 2) * r.width, hy = ((1 - this._v.y) / 2) * r.height;
      const half = Math.max(4, 0.25 * (fy - hy));
      if (py < hy - half || py > fy + 2) continue;
      const t = (py - hy) / Math.max(1, fy - hy);
      const dx = Math.abs(px - (hx + t * (fx - hx)));
      if (dx <= half && dx < bestD) {
        bestD = dx;
        best = id;
      }
    }
    return best;
  }

  // ------------------------------------------------------------------ labels
  _labels() {
    const host = this.labelLayer.getBoundingClientRect();
    const r = this.renderer.domElement.getBoundingClientRect();
    const ox = r.left - host.left, oy = r.top - host.top;
    const items = [];
    const cand = this.visible || [];
    for (const i of cand) {
      const id = this.ids[i];
      if ((this._dist[i] > LABEL_DISTANCE && id !== this.selected) || items.length > 4 * LABEL_MAX) continue;
      this._v.set(this.tops[i * 3], this.tops[i * 3 + 1], this.tops[i * 3 + 2]).project(this.camera);
      if (this._v.z >= 1 || Math.abs(this._v.x) > 1.05 || Math.abs(this._v.y) > 1.05) continue;
      const el = this._label(id);
      items.push({ id, el, x: ox + ((this._v.x + 1) / 2) * r.width, y: oy + ((1 - this._v.y) / 2) * r.height, w: el._w, h: el._h });
    }
    // the selected character first, then nearer before farther (cand is sorted so)
    const s = items.findIndex((it) => it.id === this.selected);
    if (s > 0) items.unshift(items.splice(s, 1)[0]);
    const placed = declutter(items);
    const shown = new Set();
    for (const p of placed) {
      shown.add(p.id);
      p.el.style.display = "";
      p.el.style.transform = `translate(${p.l.toFixed(1)}px, ${p.t.toFixed(1)}px)`;
      p.el.classList.toggle("selected", p.id === this.selected);
      p.el.classList.toggle("lifted", p.lift > 0);
      if (p.lift > 0) p.el.style.setProperty("--lift", `${(p.lift * (p.h + 2)).toFixed(0)}px`);
      const [e, a] = this.emotions.get(p.id) || [0, 0];
      p.el.firstChild.style.background = `#${emotionColor(e, a, this._c).getHexString()}`;
    }
    this.placedLabels = placed.map(({ id, l, t, r: rr, b }) => ({ id, left: l, top: t, right: rr, bottom: b }));
    const live = new Set(this.ids);
    for (const [id, el] of this.labels) {
      if (!live.has(id)) {
        el.remove();
        this.labels.delete(id);
      } else if (!shown.has(id)) el.style.display = "none";
    }
  }

  /** The label element of a character (made and measured once per name). */
  _label(id) {
    let el = this.labels.get(id);
    const name = this.names.get(id) || id;
    if (!el) {
      el = document.createElement("div");
      el.className = "label";
      el.innerHTML = '<span class="dot"></span><span class="name"></span>';
      el.dataset.id = id;
      this.labelLayer.appendChild(el);
      this.labels.set(id, el);
    }
    if (el._name !== name) {
      el._name = name;
      el.lastChild.textContent = name;
      el.style.display = "";
      el.style.transform = "translate(-9999px, 0)";
      el._w = el.offsetWidth;
      el._h = el.offsetHeight;
    }
    return el;
  }

  render() {
    this._follow();
    this.controls.update();
    this.camera.updateMatrixWorld();
    if (this._frame && (this._dirty || this._cameraMoved())) {
      this._build();
      this._labels();
      this._dirty = false;
    }
    this.renderer.render(this.scene, this.camera);
  }
}
