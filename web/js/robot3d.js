// The 3D view of the scan: the xArm 6 built from the project's URDF with the vendor's visual
// meshes, moved by live joint angles; the back (or board) in front of it, the planned range on the
// skin and the probe path as it grows. Base frame, z up, metres.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/OrbitControls.js';
import { STLLoader } from 'three/addons/STLLoader.js';
import { parseUrdf } from './urdf.js';

const MAX_PATH = 50000;

/** The back as the shipped phantoms place it (README, config/phantoms/*.toml): skin over the spine
 *  in the plane x = 0.55 m facing −x, L5 at z = 0.05 m, T1 at z = 0.45 m. */
export const BACK = { skinX: 0.55, l5Z: 0.05, t1Z: 0.45, halfWidth: 0.17 };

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
    this.addBack();
    this.addPath();

    this.resizeObserver = new ResizeObserver(() => this.resize());
    this.resizeObserver.observe(container);
    this.resize();
    this.disposed = false;
    this.pending = false;
  }

  async load(urdfUrl = '/robot/xarm6.urdf', visualsUrl = '/robot/visuals.json') {
    const [urdfText, visuals] = await Promise.all([
      fetch(urdfUrl).then((r) => { if (!r.ok) throw new Error(`${urdfUrl}: HTTP ${r.status}`); return r.text(); }),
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

  addBack() {
    const { skinX, halfWidth } = BACK;
    const torso = new THREE.Mesh(
      new THREE.BoxGeometry(0.22, 2 * halfWidth, 0.56),
      new THREE.MeshStandardMaterial({ color: 0xe7c2a5, roughness: 0.9, transparent: true, opacity: 0.5, depthWrite: false }));
    torso.position.set(skinX + 0.11, 0, 0.25);
    this.scene.add(torso);
    this.backMesh = torso;
    // The spine's straight line on the skin, L5 → T1 (the phantom's real curve is not published).
    const spine = new THREE.Line(
      new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(skinX - 0.001, 0, BACK.l5Z), new THREE.Vector3(skinX - 0.001, 0, BACK.t1Z)]),
      new THREE.LineDashedMaterial({ color: 0x7a5230, dashSize: 0.01, gapSize: 0.008 }));
    spine.computeLineDistances();
    this.scene.add(spine);
    // The planned range: a band on the skin, set by setPlan().
    this.plan = new THREE.Mesh(new THREE.PlaneGeometry(1, 1),
      new THREE.MeshBasicMaterial({ color: 0x1f66c1, transparent: true, opacity: 0.28, side: THREE.DoubleSide, depthWrite: false }));
    this.plan.rotation.y = Math.PI / 2;
    this.plan.visible = false;
    this.scene.add(this.plan);
  }

  /** The planned sweep along the spine from L5: start and length in metres (length null: to T1). */
  setPlan(startM, lengthM) {
    const z0 = BACK.l5Z + startM;
    const z1 = lengthM ? Math.min(BACK.t1Z, z0 + lengthM) : BACK.t1Z;
    if (!(z1 > z0)) { this.plan.visible = false; return; }
    this.plan.scale.set(z1 - z0, 0.06, 1);
    this.plan.position.set(BACK.skinX - 0.002, 0, (z0 + z1) / 2);
    this.plan.visible = true;
    this.requestRender();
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
