// The 3D view: the cloud's points, the mesh (a GLB from the API), a wireframe overlay and the
// region box, with orbit controls and a light that follows the camera. Renders on demand only.

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";

export const BACKGROUND = 0x22262e;

export class Viewer {
  constructor(container) {
    this.container = container;
    // preserveDrawingBuffer: the canvas can be read back (screenshots, the browser test).
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio);
    this.renderer.setClearColor(BACKGROUND);
    container.appendChild(this.renderer.domElement);

    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.01, 1000);
    this.scene.add(this.camera);
    this.scene.add(new THREE.HemisphereLight(0xf4f6ff, 0x3a3f4a, 1.6));
    const headlight = new THREE.DirectionalLight(0xffffff, 2.2);
    headlight.position.set(0.6, 1.0, 0.4);  // camera space: from above-right of the eye
    this.camera.add(headlight);

    this.up = "y";
    this.makeControls();

    this.meshMaterial = new THREE.MeshStandardMaterial({
      color: 0xc9d3e3, roughness: 0.6, metalness: 0.0, side: THREE.DoubleSide,
      polygonOffset: true, polygonOffsetFactor: 1, polygonOffsetUnits: 1,  // wireframe on top
    });
    // a mesh whose GLB has vertex colours (COLOR_0: the scan's colours) is drawn in them
    this.colourMaterial = new THREE.MeshStandardMaterial({
      vertexColors: true, roughness: 0.75, metalness: 0.0, side: THREE.DoubleSide,
      polygonOffset: true, polygonOffsetFactor: 1, polygonOffsetUnits: 1,
    });
    this.wireMaterial = new THREE.MeshBasicMaterial({
      color: 0x16213a, wireframe: true, transparent: true, opacity: 0.5,
    });
    this.pointMaterial = new THREE.PointsMaterial({ color: 0xff8a3d, size: 2, sizeAttenuation: false });
    this.mesh = null;
    this.wire = null;
    this.points = null;
    this.regionBox = null;
    this.visible = { mesh: true, points: true, wireframe: false };

    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  makeControls() {
    if (this.controls) this.controls.dispose();
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.addEventListener("change", () => this.render());
  }

  /** Which axis points up ("y" or "z"): the orbit turns about it, and the view is reframed. */
  setUp(axis, bounds) {
    this.up = axis === "z" ? "z" : "y";
    this.camera.up.set(0, this.up === "y" ? 1 : 0, this.up === "z" ? 1 : 0);
    this.container.dataset.up = this.up;
    this.makeControls();  // OrbitControls reads the up axis when made
    if (bounds) this.frame(bounds);
  }

  resize() {
    const { clientWidth: width, clientHeight: height } = this.container;
    if (!width || !height) return;
    this.renderer.setSize(width, height);
    this.camera.aspect = width / height;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  render() {
    this.renderer.render(this.scene, this.camera);
  }

  /** Look at a box {min, max} from a three-quarter view; point size follows its diagonal. */
  frame({ min, max }) {
    const box = new THREE.Box3(new THREE.Vector3(...min), new THREE.Vector3(...max));
    const centre = box.getCenter(new THREE.Vector3());
    const radius = Math.max(box.getSize(new THREE.Vector3()).length() / 2, 1e-6);
    const distance = radius / Math.sin(THREE.MathUtils.degToRad(this.camera.fov / 2)) * 0.9;
    const eye = this.up === "z" ? new THREE.Vector3(0.9, -1.2, 0.6) : new THREE.Vector3(0.9, 0.6, 1.2);
    this.camera.position.copy(centre).add(eye.normalize().multiplyScalar(distance));
    this.camera.near = distance / 100;
    this.camera.far = distance * 100;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(centre);
    this.controls.update();
    this.render();
  }

  /** Show a flat [x0, y0, z0, …] array as points (replacing any earlier cloud). */
  showPoints(positions) {
    this.clearPoints();
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute("position", new THREE.BufferAttribute(positions, 3));
    this.points = new THREE.Points(geometry, this.pointMaterial);
    this.points.visible = this.visible.points;
    this.scene.add(this.points);
    this.render();
  }

  clearPoints() {
    if (!this.points) return;
    this.scene.remove(this.points);
    this.points.geometry.dispose();
    this.points = null;
  }

  /** Replace the mesh with the one in a GLB; resolves to {faces, vertices, coloured, bounds}
   * as drawn (bounds: {min, max} of the mesh). */
  async showMesh(glb) {
    const gltf = await new GLTFLoader().parseAsync(glb, "");
    gltf.scene.updateMatrixWorld(true);
    let source = null;
    gltf.scene.traverse((node) => { if (node.isMesh && !source) source = node; });
    if (!source) throw new Error("the GLB holds no mesh");
    // The API writes one mesh per GLB, float32 positions about a float64 node translation
    // (georeferenced clouds): the translation stays in the object's matrix, where three.js
    // cancels it against the camera in double precision, not baked into float32 vertices.
    const geometry = source.geometry.clone();
    const matrix = source.matrixWorld.clone();
    if (!geometry.getAttribute("normal")) geometry.computeVertexNormals();
    this.clearMesh();
    const coloured = Boolean(geometry.getAttribute("color"));
    this.mesh = new THREE.Mesh(geometry, coloured ? this.colourMaterial : this.meshMaterial);
    this.wire = new THREE.Mesh(geometry, this.wireMaterial);
    for (const object of [this.mesh, this.wire]) {
      object.matrixAutoUpdate = false;
      object.matrix.copy(matrix);
    }
    this.scene.add(this.mesh, this.wire);
    this.setVisible(this.visible);
    const vertices = geometry.getAttribute("position").count;
    geometry.computeBoundingBox();
    const { min, max } = geometry.boundingBox.clone().applyMatrix4(matrix);
    return { vertices, faces: geometry.index ? geometry.index.count / 3 : vertices / 3, coloured,
      bounds: { min: min.toArray(), max: max.toArray() } };
  }

  clearMesh() {
    if (!this.mesh) return;
    this.scene.remove(this.mesh, this.wire);
    this.mesh.geometry.dispose();
    this.mesh = this.wire = null;
  }

  /** {mesh, points, wireframe}: which layers are drawn. */
  setVisible(visible) {
    this.visible = { ...this.visible, ...visible };
    if (this.mesh) {
      this.mesh.visible = this.visible.mesh;
      this.wire.visible = this.visible.wireframe;
    }
    if (this.points) this.points.visible = this.visible.points;
    this.render();
  }

  /** Outline the region box {min, max}, or remove it (null). */
  setRegion(region) {
    if (this.regionBox) this.scene.remove(this.regionBox);
    this.regionBox = null;
    if (region) {
      const box = new THREE.Box3(new THREE.Vector3(...region.min), new THREE.Vector3(...region.max));
      this.regionBox = new THREE.Box3Helper(box, 0x4fd1c5);
      this.scene.add(this.regionBox);
    }
    this.render();
  }
}
