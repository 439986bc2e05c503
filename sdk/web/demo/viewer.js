// three.js views of a predicted skull: the 3D viewer (orbit, front/side views) and the photo overlay
// (the same mesh drawn through the fitted weak-perspective pose with an orthographic camera in image
// pixels, z-buffered, Lambert-shaded and semi-transparent over the photo).

import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { PART_COLOURS } from 'cranio-web';

const DEFAULT_COLOUR = [0.9, 0.9, 0.9];

/**
 * A BufferGeometry of the skull with per-part vertex colours. No normals: the bundle's triangles are not
 * consistently wound (area-weighted vertex normals cancel), so the materials shade flat from screen-space
 * derivatives, which face the viewer whatever the winding, and draw both sides.
 */
function skullGeometry(mesh) {
  const g = new THREE.BufferGeometry();
  g.setAttribute('position', new THREE.BufferAttribute(mesh.vertices, 3));
  const colours = new Float32Array(mesh.vertices.length);
  const c = new THREE.Color();
  for (let i = 0; i < mesh.vertices.length / 3; i++) {
    const rgb = PART_COLOURS[mesh.partNames[mesh.parts[i]]] || DEFAULT_COLOUR;
    c.setRGB(rgb[0], rgb[1], rgb[2], THREE.LinearSRGBColorSpace);
    colours.set([c.r, c.g, c.b], 3 * i);
  }
  g.setAttribute('color', new THREE.BufferAttribute(colours, 3));
  g.setIndex(new THREE.BufferAttribute(mesh.faces, 1));
  g.computeBoundingSphere();
  return g;
}

/** The 3D viewer: orbit with the mouse; renders on demand only (no animation loop). */
export class SkullViewer {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(2, globalThis.devicePixelRatio || 1));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x20242b);
    this.camera = new THREE.PerspectiveCamera(30, 1, 1, 5000);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x3a3028, 1.2));
    this.key = new THREE.DirectionalLight(0xffffff, 2.0);
    this.camera.add(this.key); // light from just above the camera, wherever it orbits
    this.key.position.set(0.3, 0.6, 1);
    this.scene.add(this.camera);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.addEventListener('change', () => this.render());
    this.mesh = null;
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
  }

  resize() {
    const w = this.canvas.clientWidth || 400;
    const h = this.canvas.clientHeight || 400;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  /** Show a cranio Mesh (mm, head frame: +y up, +z anterior). */
  show(mesh) {
    if (this.mesh) {
      this.scene.remove(this.mesh);
      this.mesh.geometry.dispose();
    }
    const material = new THREE.MeshStandardMaterial({ vertexColors: true, roughness: 0.75, metalness: 0.0, flatShading: true, side: THREE.DoubleSide });
    this.mesh = new THREE.Mesh(skullGeometry(mesh), material);
    this.scene.add(this.mesh);
    this.view('front');
  }

  /** 'front' (facing the skull), 'side' (subject's left) or 'top'. */
  view(which) {
    if (!this.mesh) return this.render();
    const s = this.mesh.geometry.boundingSphere;
    const d = s.radius / Math.sin(THREE.MathUtils.degToRad(this.camera.fov / 2)) * 1.05;
    const dir = { front: [0, 0, 1], side: [1, 0, 0], top: [0, 1, 0.001] }[which] || [0, 0, 1];
    this.controls.target.copy(s.center);
    this.camera.position.set(s.center.x + d * dir[0], s.center.y + d * dir[1], s.center.z + d * dir[2]);
    this.camera.near = d / 10;
    this.camera.far = d * 10;
    this.camera.updateProjectionMatrix();
    this.controls.update();
    this.render();
  }

  render() { this.renderer.render(this.scene, this.camera); }
}

/**
 * The overlay: a transparent WebGL canvas laid over the photo canvas, drawing each face's skull
 * through its pose. A depth-only pass first, then colour where depth equals the nearest surface, so
 * the semi-transparent bone shows its front surface only (no see-through tangle of back faces).
 */
export class SkullOverlay {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, alpha: true, antialias: true, preserveDrawingBuffer: true, premultipliedAlpha: false });
    this.renderer.setClearColor(0x000000, 0);
    this.scene = new THREE.Scene();
    this.scene.add(new THREE.AmbientLight(0xffffff, 0.45));
    const light = new THREE.DirectionalLight(0xffffff, 1.6);
    light.position.set(0, 0, 1); // from the camera: Lambert shading by the angle to the view direction
    this.scene.add(light);
    this.camera = new THREE.OrthographicCamera(0, 1, 0, -1, 1, 2e5);
    this.camera.position.set(0, 0, 1e5);
    this.objects = [];
    this.opacity = 0.72;
  }

  /** Draw `faces` (cranio Face objects) for an image of `width` x `height` px. */
  show(faces, width, height) {
    for (const o of this.objects) {
      this.scene.remove(o);
      o.geometry.dispose();
    }
    this.objects = [];
    this.canvas.width = width;
    this.canvas.height = height;
    this.renderer.setPixelRatio(1);
    this.renderer.setSize(width, height, false);
    // image px (u right, v down, z away from the camera) -> three's (x right, y up, z towards the viewer)
    this.camera.left = 0;
    this.camera.right = width;
    this.camera.top = 0;
    this.camera.bottom = -height;
    this.camera.updateProjectionMatrix();
    const flip = new THREE.Matrix4().makeScale(1, -1, -1);
    for (const f of faces) {
      const geometry = skullGeometry(f.skull);
      const R = f.pose.matrix;
      const s = f.pose.scale;
      const [tx, ty, tz] = f.pose.translation;
      const pose = new THREE.Matrix4().set(
        s * R[0], s * R[1], s * R[2], tx,
        s * R[3], s * R[4], s * R[5], ty,
        s * R[6], s * R[7], s * R[8], tz,
        0, 0, 0, 1);
      const m = flip.clone().multiply(pose);
      const depth = new THREE.Mesh(geometry, new THREE.MeshBasicMaterial({ colorWrite: false, side: THREE.DoubleSide }));
      const colour = new THREE.Mesh(geometry, new THREE.MeshLambertMaterial({
        vertexColors: true, flatShading: true, side: THREE.DoubleSide, transparent: true, opacity: this.opacity,
        depthWrite: false, depthFunc: THREE.LessEqualDepth,
      }));
      depth.renderOrder = 0;
      colour.renderOrder = 1;
      for (const o of [depth, colour]) {
        o.matrixAutoUpdate = false;
        o.matrix.copy(m);
        this.scene.add(o);
        this.objects.push(o);
      }
    }
    this.renderer.render(this.scene, this.camera);
  }
}
