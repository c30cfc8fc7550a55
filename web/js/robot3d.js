// The 3D view of the scan: the xArm 6 built from the URDF the server's control thread uses
// (GET /api/v1/robot/description) with the vendor's visual meshes, moved by live joint angles; the
// configured phantom's back in front of it (GET /api/v1/robot/scene: a skin height field, L5, T1
// and the straight axis between them), the scan's planned range on the skin
// (GET /api/v1/scans/{id}/plan) and the probe path as it grows. Base frame, z up, metres.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/OrbitControls.js';
import { STLLoader } from 'three/addons/STLLoader.js';
import { parseUrdf } from './urdf.js';

const MAX_PATH = 50000;
/** The back's skin colour (drawn translucent). */
const SKIN = 0xe7c2a5;

export class RobotView {
  constructor(container) {
    this.container = container;
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(2, window.devicePixelRatio || 1));
    this.canvas = this.renderer.domElement;
    this.canvas.setAttribute('role', 'img');
    this.canvas.setAttribute('aria-label', '3D view of the arm, the back, the planned range and the probe path');
    this.canvas.tabIndex = 0;
    container.prepend(this.canvas);

    const scene = (this.scene = new THREE.Scene());
    scene.background = new THREE.Color(0xe9eef4);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.01, 20);
    this.camera.up.set(0, 0, 1);
    this.camera.position.set(-0.5, -1.2, 0.8);
    this.controls = new OrbitControls(this.camera, this.canvas);
    this.controls.target.set(0.3, 0, 0.3);
    this.controls.enableDamping = false;
    this.controls.addEventListener('change', () => this.requestRender());
    this.controls.listenToKeyEvents(this.canvas);
    this.controls.update();

    scene.add(new THREE.HemisphereLight(0xffffff, 0x8a96a6, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(-1, -1.5, 2.5);
    scene.add(sun);
    const grid = new THREE.GridHelper(1.6, 16, 0x9aa6b5, 0xc8d0da);
    grid.rotation.x = Math.PI / 2;
    grid.position.set(0.3, 0, 0);
    scene.add(grid);
    scene.add(new THREE.AxesHelper(0.12));

    this.joints = new Map(); // name → { joint, motion: Object3D }
    this.addPath();

    this.resizeObserver = new ResizeObserver(() => this.resize());
    this.resizeObserver.observe(container);
    this.resize();
    this.disposed = false;
    this.pending = false;
  }

  async load(urdfUrl = '/api/v1/robot/description', visualsUrl = '/robot/visuals.json') {
    const [urdfText, visuals] = await Promise.all([
      fetch(urdfUrl, { credentials: 'same-origin' }).then((r) => { if (!r.ok) throw new Error(`${urdfUrl}: HTTP ${r.status}`); return r.text(); }),
      fetch(visualsUrl).then((r) => { if (!r.ok) throw new Error(`${visualsUrl}: HTTP ${r.status}`); return r.json(); }),
    ]);
    this.urdf = parseUrdf(urdfText);
    const linkObj = new Map();
    const make = (name) => {
      const g = new THREE.Group();
      g.name = name;
      linkObj.set(name, g);
      return g;
    };
    const root = make(this.urdf.root);
    this.scene.add(root);
    const byParent = new Map();
    for (const j of this.urdf.joints) {
      if (!byParent.has(j.parent)) byParent.set(j.parent, []);
      byParent.get(j.parent).push(j);
    }
    const build = (name) => {
      for (const j of byParent.get(name) || []) {
        const origin = new THREE.Group();
        origin.position.set(...j.xyz);
        origin.quaternion.setFromEuler(new THREE.Euler(j.rpy[0], j.rpy[1], j.rpy[2], 'ZYX'));
        const motion = new THREE.Group();
        origin.add(motion);
        const child = make(j.child);
        motion.add(child);
        linkObj.get(name).add(origin);
        if (j.type === 'revolute' || j.type === 'continuous') {
          this.joints.set(j.name, { joint: j, motion, axis: new THREE.Vector3(...j.axis).normalize() });
        }
        build(j.child);
      }
    };
    build(this.urdf.root);
    this.linkObj = linkObj;
    this.jointOrder = this.urdf.joints.filter((j) => j.type === 'revolute' || j.type === 'continuous').map((j) => j.name);

    const loader = new STLLoader();
    const base = new URL(visualsUrl, location.href);
    const jobs = [];
    for (const [linkName, v] of Object.entries(visuals.links)) {
      const parent = linkObj.get(linkName);
      if (!parent) continue;
      const mat = new THREE.MeshStandardMaterial({ color: v.color || '#cccccc', metalness: 0.1, roughness: 0.6 });
      if (v.mesh) {
        const url = new URL(v.mesh, base).href;
        jobs.push(fetch(url).then((r) => { if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`); return r.arrayBuffer(); }).then((buf) => {
          const geom = loader.parse(buf);
          geom.computeVertexNormals();
          parent.add(new THREE.Mesh(geom, mat));
        }));
      } else if (v.cylinder) {
        const c = v.cylinder;
        const m = new THREE.Mesh(new THREE.CylinderGeometry(c.radius, c.radius, c.length, 32), mat);
        m.rotation.x = Math.PI / 2; // three's cylinder is along y; the URDF tool is along z
        m.position.z = c.z || 0;
        parent.add(m);
      } else if (v.box) {
        const b = v.box;
        const m = new THREE.Mesh(new THREE.BoxGeometry(...b.size), mat);
        m.position.z = b.z || 0;
        parent.add(m);
      }
    }
    await Promise.all(jobs);
    this.loaded = true;
    this.requestRender();
  }

  /** Joint angles in the URDF's order of movable joints, rad. */
  setJoints(q) {
    if (!this.jointOrder) return;
    for (let i = 0; i < this.jointOrder.length && i < q.length; i++) {
      const j = this.joints.get(this.jointOrder[i]);
      if (Number.isFinite(q[i])) j.motion.quaternion.setFromAxisAngle(j.axis, q[i]);
    }
    this.requestRender();
  }

  /** The back the probe faces, from GET /api/v1/robot/scene: the skin's height field as a
   *  translucent mesh, L5 and T1 marked, the straight L5–T1 axis dashed just above the skin. */
  setScene(scene) {
    const { rows, cols, points } = scene.skin;
    if (!(rows >= 2 && cols >= 2) || points.length !== rows * cols) throw new Error(`the scene's skin mesh is ${rows} × ${cols} with ${points.length} points`);
    this.clearGroup('backGroup');
    const group = (this.backGroup = new THREE.Group());
    const pos = new Float32Array(points.length * 3);
    points.forEach((p, i) => pos.set(p, 3 * i));
    const index = [];
    for (let i = 0; i + 1 < rows; i++) {
      for (let j = 0; j + 1 < cols; j++) {
        const a = i * cols + j, b = a + 1, c = a + cols, d = c + 1;
        index.push(a, c, b, b, c, d);
      }
    }
    const geom = new THREE.BufferGeometry();
    geom.setAttribute('position', new THREE.BufferAttribute(pos, 3));
    geom.setIndex(index);
    geom.computeVertexNormals();
    this.backMesh = new THREE.Mesh(geom, new THREE.MeshStandardMaterial({
      color: SKIN, roughness: 0.9, transparent: true, opacity: 0.6, side: THREE.DoubleSide, depthWrite: false }));
    group.add(this.backMesh);
    // Drawn a little outside the skin (along the back's outward normal) so that it shows.
    const out = new THREE.Vector3(...scene.frame.out).normalize();
    const lift = (p, d) => new THREE.Vector3(...p).addScaledVector(out, d);
    const axis = new THREE.Line(
      new THREE.BufferGeometry().setFromPoints([lift(scene.axis[0], 0.004), lift(scene.axis[1], 0.004)]),
      new THREE.LineDashedMaterial({ color: 0x7a5230, dashSize: 0.01, gapSize: 0.008 }));
    axis.computeLineDistances();
    group.add(axis);
    for (const p of [scene.l5, scene.t1]) {
      const m = new THREE.Mesh(new THREE.SphereGeometry(0.005, 12, 8), new THREE.MeshBasicMaterial({ color: 0x7a5230 }));
      m.position.copy(lift(p, 0.002));
      group.add(m);
    }
    this.scene.add(group);
    this.sceneData = scene;
    // Look between the arm's base and the middle of the back.
    const mid = lift(scene.l5, 0).add(lift(scene.t1, 0)).multiplyScalar(0.5);
    this.controls.target.set(0.55 * mid.x, 0.5 * mid.y, mid.z);
    this.controls.update();
    const ds = this.container.dataset;
    ds.phantom = scene.phantom.name;
    ds.scenePoints = String(points.length);
    ds.backVertices = String(geom.attributes.position.count);
    ds.backTriangles = String(index.length / 3);
    this.requestRender();
  }

  /** The scan's planned range, from GET /api/v1/scans/{id}/plan: a band on the skin between the
   *  plan's left and right edges from its start to its end. */
  setPlan(plan) {
    this.clearGroup('planGroup');
    const pts = plan.points || [];
    if (pts.length < 2) return;
    const pos = new Float32Array(pts.length * 2 * 3);
    const lifted = (p, n) => [p[0] + 0.0015 * n[0], p[1] + 0.0015 * n[1], p[2] + 0.0015 * n[2]];
    pts.forEach((p, i) => {
      pos.set(lifted(p.left, p.normal), 6 * i);
      pos.set(lifted(p.right, p.normal), 6 * i + 3);
    });
    const index = [];
    for (let i = 0; i + 1 < pts.length; i++) {
      const a = 2 * i, b = a + 1, c = a + 2, d = a + 3;
      index.push(a, c, b, b, c, d);
    }
    const geom = new THREE.BufferGeometry();
    geom.setAttribute('position', new THREE.BufferAttribute(pos, 3));
    geom.setIndex(index);
    const group = (this.planGroup = new THREE.Group());
    this.plan = new THREE.Mesh(geom, new THREE.MeshBasicMaterial({
      color: 0x1f66c1, transparent: true, opacity: 0.4, side: THREE.DoubleSide, depthWrite: false,
      polygonOffset: true, polygonOffsetFactor: -2, polygonOffsetUnits: -2 }));
    this.plan.renderOrder = 2;
    group.add(this.plan);
    // The centre line over the straight axis, start to end.
    const centre = new THREE.Line(
      new THREE.BufferGeometry().setFromPoints(pts.map((p) => new THREE.Vector3(...lifted(p.centre, p.normal)))),
      new THREE.LineBasicMaterial({ color: 0x1f66c1 }));
    group.add(centre);
    this.scene.add(group);
    const ds = this.container.dataset;
    ds.planStart = plan.start.map((x) => x.toFixed(5)).join(',');
    ds.planEnd = plan.end.map((x) => x.toFixed(5)).join(',');
    ds.planPoints = String(pts.length);
    this.requestRender();
  }

  clearGroup(key) {
    const g = this[key];
    if (!g) return;
    this.scene.remove(g);
    g.traverse((o) => { o.geometry?.dispose(); o.material?.dispose(); });
    this[key] = null;
  }

  /** Where a base-frame point is drawn on the canvas, CSS pixels from its top left (a test hook). */
  screenOf(p) {
    const v = new THREE.Vector3(...p).project(this.camera);
    const w = this.container.clientWidth || 1, h = this.container.clientHeight || 1;
    return [(v.x + 1) / 2 * w, (1 - v.y) / 2 * h];
  }

  addPath() {
    const geom = new THREE.BufferGeometry();
    this.pathPositions = new Float32Array(MAX_PATH * 3);
    geom.setAttribute('position', new THREE.BufferAttribute(this.pathPositions, 3));
    geom.setDrawRange(0, 0);
    // Drawn over everything: the probe face is pressed into the (translucent) back.
    this.path = new THREE.Line(geom, new THREE.LineBasicMaterial({ color: 0xd12f2f, depthTest: false, transparent: true }));
    this.path.frustumCulled = false;
    this.path.renderOrder = 10;
    this.pathCount = 0;
    this.scene.add(this.path);
    this.tip = new THREE.Mesh(new THREE.SphereGeometry(0.006, 16, 12), new THREE.MeshBasicMaterial({ color: 0xd12f2f, depthTest: false, transparent: true }));
    this.tip.renderOrder = 11;
    this.tip.visible = false;
    this.scene.add(this.tip);
  }

  /** Adds a probe position (m) to the path, skipping points closer than 0.5 mm to the last one. */
  addPathPoint(p) {
    if (!p || !p.every(Number.isFinite)) return;
    this.tip.position.set(p[0], p[1], p[2]);
    this.tip.visible = true;
    const n = this.pathCount;
    if (n > 0) {
      const i = 3 * (n - 1), a = this.pathPositions;
      const d = Math.hypot(a[i] - p[0], a[i + 1] - p[1], a[i + 2] - p[2]);
      if (d < 0.0005) { this.requestRender(); return; }
    }
    if (n >= MAX_PATH) return;
    this.pathPositions.set(p, 3 * n);
    this.pathCount = n + 1;
    const geom = this.path.geometry;
    geom.attributes.position.needsUpdate = true;
    geom.attributes.position.addUpdateRange?.(3 * n, 3);
    geom.setDrawRange(0, this.pathCount);
    this.requestRender();
  }

  clearPath() {
    this.pathCount = 0;
    this.path.geometry.setDrawRange(0, 0);
    this.tip.visible = false;
    this.requestRender();
  }

  resize() {
    const w = this.container.clientWidth || 1, h = this.container.clientHeight || 1;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.requestRender();
  }

  requestRender() {
    if (this.pending || this.disposed) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      if (this.disposed) return;
      this.renderer.render(this.scene, this.camera);
      this.frames = (this.frames || 0) + 1;
      this.canvas.dataset.frames = String(this.frames);
      // Where L5 and T1 are drawn (CSS pixels), for tests and tools.
      if (this.sceneData) {
        this.canvas.dataset.l5Px = this.screenOf(this.sceneData.l5).map((x) => x.toFixed(1)).join(',');
        this.canvas.dataset.t1Px = this.screenOf(this.sceneData.t1).map((x) => x.toFixed(1)).join(',');
      }
    });
  }

  dispose() {
    this.disposed = true;
    this.resizeObserver.disconnect();
    this.controls.dispose();
    this.scene.traverse((o) => {
      if (o.geometry) o.geometry.dispose();
      if (o.material) o.material.dispose();
    });
    this.renderer.dispose();
    this.renderer.forceContextLoss();
    this.canvas.remove();
  }
}
