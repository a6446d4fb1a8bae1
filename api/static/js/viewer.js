// The 3D view: animated.glb (pipeline/meshio.py: mm vertex data under a node scaled by 0.001
// and turned upright, morph targets keyed by the run's time in s) with the measured tips over
// it, on one clock.
//
// The .glb is upright already (+y up, as glTF says). The tips are in helixlab's base frame
// (z up, mm), so they go under a root rotated −90° about x, which takes +z to +y, as the
// .glb's node does.

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { h } from "./dom.js";

export const BACKGROUND = "#1d2330";
export const TIP_COLOUR = "#ff3b30";
const MM_TO_M = 0.001;

/**
 * Show `glb` (an ArrayBuffer of animated.glb) and the tips of `frames` (the /track frames:
 * `t_s`, `tip_mm`) in `host`, with play/pause and a time slider. Freed when `signal` aborts.
 * The canvas carries `data-background`; `host.dataset.state` becomes "ready" once a frame is
 * drawn, and `host.dataset.time` follows the clock (s).
 */
export async function createViewer(host, glb, frames, signal) {
  const canvas = h("canvas", { dataset: { background: BACKGROUND } });
  const playButton = h("button", { type: "button", class: "play" }, "Pause");
  const slider = h("input", {
    type: "range",
    min: 0,
    max: 0,
    step: "any",
    value: 0,
    "aria-label": "time (s)",
  });
  const clock = h("output", {}, "t = 0.000 s");
  host.append(canvas, h("div", { class: "controls" }, playButton, slider, clock));

  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  } catch (error) {
    throw new Error(`this browser offers no WebGL (${error.message})`);
  }
  renderer.setPixelRatio(window.devicePixelRatio);
  const gltf = await new GLTFLoader().parseAsync(glb, "");

  const scene = new THREE.Scene();
  scene.background = new THREE.Color(BACKGROUND);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x30343c, 2.0));
  const sun = new THREE.DirectionalLight(0xffffff, 2.2);
  sun.position.set(1, 2, 1.5);
  scene.add(sun);

  const root = new THREE.Group(); // base frame: z up
  root.rotation.x = -Math.PI / 2;
  scene.add(root, gltf.scene);

  const tips = frames
    .filter((f) => Array.isArray(f.tip_mm) && f.tip_mm.every((c) => c != null))
    .map((f) => ({ t: f.t_s, p: new THREE.Vector3(...f.tip_mm).multiplyScalar(MM_TO_M) }));
  const trail = new THREE.Points(
    new THREE.BufferGeometry().setFromPoints(tips.map((tip) => tip.p)),
    new THREE.PointsMaterial({ color: TIP_COLOUR, size: 3, sizeAttenuation: false }),
  );
  root.add(trail);

  const clip = gltf.animations[0];
  const mixer = new THREE.AnimationMixer(gltf.scene);
  const duration = clip ? clip.duration : Math.max(0, ...tips.map((tip) => tip.t));
  if (clip) mixer.clipAction(clip).play();

  // frame the rest shape, the final shape and every tip
  const box = new THREE.Box3();
  for (const t of [0, duration]) {
    setTime(t);
    scene.updateMatrixWorld(true);
    box.expandByObject(gltf.scene, true);
  }
  box.expandByObject(trail);
  const size = box.getSize(new THREE.Vector3()).length() || 0.02;
  const centre = box.getCenter(new THREE.Vector3());

  const marker = new THREE.Mesh(
    new THREE.SphereGeometry(size * 0.015, 16, 12),
    new THREE.MeshBasicMaterial({ color: TIP_COLOUR }),
  );
  root.add(marker);

  const camera = new THREE.PerspectiveCamera(40, 1, size / 1000, size * 100);
  camera.position
    .copy(centre)
    .add(new THREE.Vector3(0.9, 0.7, 1.2).normalize().multiplyScalar(size * 1.1));
  const controls = new OrbitControls(camera, canvas);
  controls.target.copy(centre);
  controls.update();

  let time = 0;
  let playing = true;
  let last = performance.now();
  slider.max = String(duration);

  function setTime(t) {
    // the clip repeats: its last key would wrap to the first, so stop a hair before it
    if (clip) mixer.setTime(Math.min(Math.max(t, 0), duration * (1 - 1e-9)));
  }

  function tipAt(t) {
    let lo = 0;
    let hi = tips.length - 1;
    if (hi < 0 || tips[0].t > t) return null;
    while (lo < hi) {
      const mid = (lo + hi + 1) >> 1;
      if (tips[mid].t <= t) lo = mid;
      else hi = mid - 1;
    }
    return tips[lo];
  }

  function show(t) {
    time = t;
    setTime(t);
    const tip = tipAt(t);
    marker.visible = tip != null;
    if (tip) marker.position.copy(tip.p);
    clock.value = `t = ${t.toFixed(3)} s`;
    host.dataset.time = t.toFixed(4);
  }

  function resize() {
    const width = canvas.clientWidth;
    const height = canvas.clientHeight;
    const ratio = renderer.getPixelRatio();
    if (
      width &&
      height &&
      (canvas.width !== Math.floor(width * ratio) || canvas.height !== Math.floor(height * ratio))
    ) {
      renderer.setSize(width, height, false);
      camera.aspect = width / height;
      camera.updateProjectionMatrix();
    }
  }

  let frame = 0;
  function tick(now) {
    const dt = (now - last) / 1000;
    last = now;
    if (playing && duration > 0) {
      show((time + dt) % duration);
      slider.value = String(time);
    }
    resize();
    controls.update();
    renderer.render(scene, camera);
    host.dataset.state = "ready";
    frame = requestAnimationFrame(tick);
  }

  playButton.addEventListener("click", () => {
    playing = !playing;
    playButton.textContent = playing ? "Pause" : "Play";
    host.dataset.playing = String(playing);
    last = performance.now();
  });
  slider.addEventListener("input", () => show(Number(slider.value)));
  host.dataset.duration = String(duration);
  host.dataset.playing = "true";
  show(0);
  frame = requestAnimationFrame(tick);

  signal.addEventListener(
    "abort",
    () => {
      cancelAnimationFrame(frame);
      controls.dispose();
      scene.traverse((object) => {
        object.geometry?.dispose();
        for (const material of [object.material ?? []].flat()) material.dispose();
      });
      renderer.dispose();
    },
    { once: true },
  );
}
