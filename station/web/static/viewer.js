// The 3D view: the deviation-coloured scan (points) over the version's model (STL), with
// OrbitControls to rotate and zoom, and a click that picks the region under the pointer.
// three.js comes from node_modules through the page's import map.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { STLLoader } from "three/addons/loaders/STLLoader.js";

const MAGIC = "SSC1";

// Decode /api/versions/<id>/cloud.bin (layout in station/web/render.py:cloud_payload).
export function parseCloud(buffer) {
  const view = new DataView(buffer);
  const magic = String.fromCharCode(...new Uint8Array(buffer, 0, 4));
  if (magic !== MAGIC) throw new Error(`bad point data (magic ${magic})`);
  const n = view.getUint32(4, true);
  const scale = view.getFloat32(8, true);
  let offset = 16;
  const positions = new Float32Array(buffer, offset, n * 3);
  offset += n * 12;
  const colours = new Uint8Array(buffer, offset, n * 3);
  offset += n * 3 + ((4 - ((n * 3) % 4)) % 4);
  const regions = new Int32Array(buffer, offset, n);
  return { n, scale, positions, colours, regions };
}

export class Viewer {
  constructor(container, onPick) {
    this.container = container;
    this.onPick = onPick;
    this.renderer = new THREE.WebGLRenderer({ antialias: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.setClearColor(0x121418);
    container.replaceChildren(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(35, 1, 0.001, 1e6);
    this.camera.up.set(0, 0, 1); // turntable frame: z is up
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    // Draw only when something changed: a bench PC or tablet may render WebGL in software.
    this.controls.addEventListener("change", () => this.requestRender());
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x404050, 2.2));
    const key = new THREE.DirectionalLight(0xffffff, 1.6);
    key.position.set(1, -1, 2);
    this.scene.add(key);
    this.raycaster = new THREE.Raycaster();
    this.objects = [];
    this.versionId = null;
    this.model = null;
    this.modelVisible = true;
    // The container is hidden until its tab opens: follow its size, not the window's.
    this.observer = new ResizeObserver(() => this._resize());
    this.observer.observe(container);
    this._down = null;
    this.renderer.domElement.addEventListener("pointerdown", (e) => { this._down = [e.clientX, e.clientY]; });
    this.renderer.domElement.addEventListener("pointerup", (e) => this._click(e));
    this._pending = false;
    this._resize();
  }

  setModelVisible(visible) {
    this.modelVisible = visible;
    if (this.model) this.model.visible = visible;
    this.requestRender();
  }

  requestRender() {
    if (this._pending) return;
    this._pending = true;
    requestAnimationFrame(() => {
      this._pending = false;
      this.renderer.render(this.scene, this.camera);
      this.container.dataset.frames = String(Number(this.container.dataset.frames || 0) + 1);
    });
  }

  // Show a version: fetch its model and points, then swap them in. A newer call wins over an
  // older one still loading (the user clicked on through the history).
  show(detail) {
    if (detail.id !== this.versionId) {
      this.versionId = detail.id;
      this.loading = this._load(detail);
    }
    return this.loading;
  }

  async _load(detail) {
    const [mesh, clouds] = await Promise.all([
      detail.has.model ? this._loadModel(detail.id) : null,
      detail.has.labels ? this._loadCloud(detail.id) : null,
    ]);
    const [points, changed] = clouds || [null, null];
    const fresh = [mesh, points, changed].filter((obj) => obj !== null);
    if (this.versionId !== detail.id) {
      for (const obj of fresh) { obj.geometry.dispose(); obj.material.dispose(); }
      return;
    }
    for (const obj of this.objects) {
      this.scene.remove(obj);
      obj.geometry.dispose();
      obj.material.dispose();
    }
    this.objects = fresh;
    this.model = mesh;
    this.points = points;
    for (const obj of fresh) this.scene.add(obj);
    this._frame(detail.regions);
    this.container.dataset.version = String(detail.id);
  }

  async _loadModel(id) {
    const response = await fetch(`/api/versions/${id}/model.stl`);
    if (!response.ok) throw new Error(`model: ${response.status}`);
    const geometry = new STLLoader().parse(await response.arrayBuffer());
    geometry.computeVertexNormals();
    // A faint ghost under the points: it writes no depth and is drawn before them, so every
    // scan point shows its own colour, and the model still says where the surface was.
    const material = new THREE.MeshStandardMaterial({
      color: 0x8090a8, roughness: 0.8, metalness: 0.0, transparent: true, opacity: 0.3, depthWrite: false,
      side: THREE.DoubleSide,
    });
    const mesh = new THREE.Mesh(geometry, material);
    mesh.renderOrder = 0;
    mesh.visible = this.modelVisible;
    return mesh;
  }

  async _loadCloud(id) {
    const response = await fetch(`/api/versions/${id}/cloud.bin`);
    if (!response.ok) throw new Error(`scan points: ${response.status}`);
    const cloud = parseCloud(await response.arrayBuffer());
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute("position", new THREE.BufferAttribute(cloud.positions, 3));
    geometry.setAttribute("color", new THREE.BufferAttribute(cloud.colours, 3, true));
    geometry.computeBoundingSphere();
    // Sprites a little larger than the mean spacing, so a surface occludes what is behind it.
    const spacing = geometry.boundingSphere.radius * 2 / Math.sqrt(Math.max(cloud.n, 1)) * 1.3;
    // "transparent" only to be sorted with the model and drawn after it; the points are opaque.
    const material = new THREE.PointsMaterial({ size: spacing, vertexColors: true, sizeAttenuation: true,
      transparent: true, opacity: 1.0 });
    const points = new THREE.Points(geometry, material);
    points.renderOrder = 1;
    points.userData.regions = cloud.regions;
    points.userData.spacing = spacing;
    // The changed points again, larger and drawn last: a carve is a pit whose rim would hide it.
    const index = [];
    for (let i = 0; i < cloud.n; i += 1) if (cloud.regions[i] >= 0) index.push(i);
    let changed = null;
    if (index.length) {
      const sub = new THREE.BufferGeometry();
      const pos = new Float32Array(index.length * 3);
      const col = new Uint8Array(index.length * 3);
      index.forEach((src, k) => {
        pos.set(cloud.positions.subarray(src * 3, src * 3 + 3), k * 3);
        col.set(cloud.colours.subarray(src * 3, src * 3 + 3), k * 3);
      });
      sub.setAttribute("position", new THREE.BufferAttribute(pos, 3));
      sub.setAttribute("color", new THREE.BufferAttribute(col, 3, true));
      changed = new THREE.Points(sub, new THREE.PointsMaterial({ size: spacing * 1.8, vertexColors: true,
        sizeAttenuation: true, transparent: true, opacity: 1.0 }));
      changed.renderOrder = 2;
    }
    return [points, changed];
  }

  // Frame everything, looking from the side where the biggest change is, 30° from above.
  _frame(regions = []) {
    const box = new THREE.Box3();
    for (const obj of this.objects) box.expandByObject(obj);
    if (box.isEmpty()) return;
    const centre = box.getCenter(new THREE.Vector3());
    const radius = box.getSize(new THREE.Vector3()).length() / 2;
    const distance = radius / Math.sin(THREE.MathUtils.degToRad(this.camera.fov / 2)) * 0.85;
    this.camera.near = distance / 1000;
    this.camera.far = distance * 100;
    const direction = new THREE.Vector3(0.6, -0.8, 0);
    const biggest = [...regions].filter((r) => r.centroid).sort((a, b) => Math.abs(b.volume) - Math.abs(a.volume))[0];
    if (biggest) {
      const towards = new THREE.Vector3(...biggest.centroid).sub(centre).setZ(0);
      if (towards.lengthSq() > 0) direction.copy(towards);
    }
    direction.normalize().multiplyScalar(Math.cos(Math.PI / 6)).setZ(Math.sin(Math.PI / 6));
    this.camera.position.copy(centre).add(direction.multiplyScalar(distance));
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(centre);
    this.controls.update();
    this.requestRender();
  }

  _click(event) {
    if (!this._down || !this.points) return;
    const moved = Math.hypot(event.clientX - this._down[0], event.clientY - this._down[1]);
    if (moved > 5) return; // that was a drag (rotate), not a click
    const rect = this.renderer.domElement.getBoundingClientRect();
    const pointer = new THREE.Vector2(((event.clientX - rect.left) / rect.width) * 2 - 1,
      -((event.clientY - rect.top) / rect.height) * 2 + 1);
    this.raycaster.params.Points.threshold = this.points.userData.spacing * 1.5;
    this.raycaster.setFromCamera(pointer, this.camera);
    const hits = this.raycaster.intersectObject(this.points);
    if (!hits.length) return;
    // The nearest hit along the ray that belongs to a region wins, else the nearest hit.
    const regions = this.points.userData.regions;
    const inRegion = hits.slice(0, 40).find((h) => regions[h.index] >= 0);
    this.onPick(regions[(inRegion || hits[0]).index]);
  }

  // Where on screen (client pixels) a point of region ``id`` is drawn, or null: lets a test
  // click a region like a person would.
  regionScreenPoint(id) {
    if (!this.points) return null;
    const regions = this.points.userData.regions;
    const positions = this.points.geometry.getAttribute("position");
    const rect = this.renderer.domElement.getBoundingClientRect();
    const ray = new THREE.Vector3();
    let best = null;
    for (let i = 0; i < regions.length; i += 1) {
      if (regions[i] !== id) continue;
      ray.fromBufferAttribute(positions, i);
      const depth = ray.distanceTo(this.camera.position);
      if (best !== null && depth >= best.depth) continue;
      const ndc = ray.clone().project(this.camera);
      if (Math.abs(ndc.x) > 1 || Math.abs(ndc.y) > 1) continue;
      best = { depth, x: rect.left + ((ndc.x + 1) / 2) * rect.width, y: rect.top + ((1 - ndc.y) / 2) * rect.height };
    }
    return best && { x: best.x, y: best.y };
  }

  _resize() {
    const { clientWidth: w, clientHeight: h } = this.container;
    if (!w || !h) return;
    this.renderer.setSize(w, h);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.requestRender();
  }

  dispose() {
    this.observer.disconnect();
    this.renderer.dispose();
    this.container.replaceChildren();
  }
}
