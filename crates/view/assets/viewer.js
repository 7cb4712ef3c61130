// The NemoSplat 4D viewer: the static scene plus the dynamic set of the frame at time t,
// rendered by Spark through the water approximation of medium.js, with the input cameras.
// URL parameters (for tests and screenshots): ?frame=K&camera=input&water=on|off&ui=off shows
// only the canvas, at the input's size, from input camera K, at time K.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { SparkRenderer, SplatMesh, SparkControls } from "@sparkjsdev/spark";
import { waterModifier, setWater } from "./medium.js";

const params = new URLSearchParams(location.search);
const bare = params.get("ui") === "off";
if (bare) document.body.classList.add("bare");
const status = document.getElementById("status");
const manifest = await (await fetch("manifest.json")).json();
const frames = manifest.frames;
const n = frames.length;
const clampFrame = (k) => Math.max(0, Math.min(n - 1, k | 0));

const state = {
  t: clampFrame(Number(params.get("frame") ?? 0)),
  water: params.get("water") !== "off",
  showStatic: true,
  showDynamic: true,
  playing: false,
};

// OpenCV camera axes (x right, y down, z forward) to three.js's (x right, y up, z backward).
const CV_TO_GL = new THREE.Matrix4().makeScale(1, -1, -1);

// The canvas keeps the input's aspect ratio so that an input camera's intrinsics apply.
function canvasSize() {
  if (bare) return [manifest.width, manifest.height];
  const maxW = Math.max(320, window.innerWidth * 0.58);
  const maxH = Math.max(240, window.innerHeight - 80);
  const s = Math.min(maxW / manifest.width, maxH / manifest.height);
  return [Math.round(manifest.width * s), Math.round(manifest.height * s)];
}

const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
renderer.setPixelRatio(1);
document.getElementById("view").appendChild(renderer.domElement);
const scene = new THREE.Scene();
// Splats as gsplat draws them in its classic mode, which our CPU rasterizer follows: 0.3 px^2
// added to each 2-D covariance without an opacity correction, 3 standard deviations, alpha
// below 1/255 dropped.
const spark = new SparkRenderer({
  renderer,
  preBlurAmount: 0.3,
  blurAmount: 0,
  maxStdDev: 3,
  minAlpha: 1 / 255,
});
scene.add(spark);
const camera = new THREE.PerspectiveCamera(60, manifest.width / manifest.height, 0.01, 1000);

// A camera's projection from pixel intrinsics [fx, fy, cx, cy] of the input size.
function setProjection(k) {
  const [fx, fy, cx, cy] = k;
  const w = manifest.width, h = manifest.height, near = 0.01, far = 1000;
  camera.projectionMatrix.set(
    (2 * fx) / w, 0, 1 - (2 * cx) / w, 0,
    0, (2 * fy) / h, (2 * cy) / h - 1, 0,
    0, 0, -(far + near) / (far - near), (-2 * far * near) / (far - near),
    0, 0, -1, 0,
  );
  camera.projectionMatrixInverse.copy(camera.projectionMatrix).invert();
}

// The canvas draws at the input's size (as our CPU renders, so that small splats look the
// same) and is shown scaled to the window.
function resize() {
  const [w, h] = canvasSize();
  renderer.setSize(manifest.width, manifest.height, false);
  renderer.domElement.style.width = `${w}px`;
  renderer.domElement.style.height = `${h}px`;
}
resize();
window.addEventListener("resize", resize);

// Input camera k: pose and intrinsics.
function worldFromCamGl(f) {
  const m = new THREE.Matrix4();
  // Row-major in the manifest; Matrix4.set takes row-major arguments.
  m.set(...f.world_from_cam);
  return m.multiply(CV_TO_GL);
}

function goToCamera(k) {
  const f = frames[k];
  const m = worldFromCamGl(f);
  m.decompose(camera.position, camera.quaternion, camera.scale);
  camera.updateMatrixWorld(true);
  setProjection(f.k);
  // Orbit about the point at the scene's typical depth in front of the camera.
  remakeOrbit();
  orbit.target.copy(new THREE.Vector3(0, 0, -orbitDistance).applyMatrix4(m));
  // A new OrbitControls turns the camera to its default target: the pose is set again (the
  // orbit's own update then keeps it: the target is on the view axis, the up the camera's).
  m.decompose(camera.position, camera.quaternion, camera.scale);
  camera.updateMatrixWorld(true);
  if (!bare) orbit.update();
  showSide(k);
}

// The static scene; .spz stores x right, y up, z back (RUB), our world is RDF: 180 degrees
// about x brings it back (nemosplat_splat::spz converts the other way when writing).
const water = waterModifier();
const staticMesh = new SplatMesh({ url: manifest.static_scene, worldModifier: water.modifier });
if (manifest.static_format === "spz") staticMesh.quaternion.set(1, 0, 0, 0);
scene.add(staticMesh);

// Dynamic sets, loaded when first shown.
const dynamicMeshes = new Map();
function dynamicMesh(k) {
  if (!frames[k].dynamic) return null;
  if (!dynamicMeshes.has(k)) {
    const mesh = new SplatMesh({ url: frames[k].dynamic, worldModifier: water.modifier });
    mesh.visible = false;
    scene.add(mesh);
    dynamicMeshes.set(k, mesh);
  }
  return dynamicMeshes.get(k);
}

// The camera path and small frusta.
const centres = frames.map((f) => new THREE.Vector3().setFromMatrixPosition(worldFromCamGl(f)));
// Distances in scene units: the orbit pivots at about the path's span in front of a camera,
// and the frusta are drawn at half the median step between neighbouring cameras.
let orbitDistance = 1;
let frustumSize = 0.05;
{
  const span = centres.reduce((a, c) => Math.max(a, c.distanceTo(centres[0])), 0);
  orbitDistance = Math.max(0.5, span);
  const steps = centres.slice(1).map((c, i) => c.distanceTo(centres[i])).sort((a, b) => a - b);
  const median = steps.length ? steps[steps.length >> 1] : 0;
  frustumSize = median > 0 ? 0.5 * median : 0.02 * orbitDistance;
}
const pathGroup = new THREE.Group();
{
  const line = new THREE.Line(
    new THREE.BufferGeometry().setFromPoints(centres),
    new THREE.LineBasicMaterial({ color: 0xffcc33 }),
  );
  pathGroup.add(line);
  const pts = [];
  const s = frustumSize;
  for (const f of frames) {
    const m = worldFromCamGl(f);
    const o = new THREE.Vector3().setFromMatrixPosition(m);
    const corners = [[-1, -0.75], [1, -0.75], [1, 0.75], [-1, 0.75]].map(([x, y]) =>
      new THREE.Vector3(x * s, y * s, -1.5 * s).applyMatrix4(m));
    for (let i = 0; i < 4; i++) pts.push(o, corners[i], corners[i], corners[(i + 1) % 4]);
  }
  pathGroup.add(new THREE.LineSegments(
    new THREE.BufferGeometry().setFromPoints(pts),
    new THREE.LineBasicMaterial({ color: 0xff8833 }),
  ));
}
if (!bare) scene.add(pathGroup);

// The orbit keeps the camera's up as it was when the orbit was made: it is made again at each
// jump, with the input camera's own up, so that the jump shows that camera's roll.
let orbit = new OrbitControls(camera, renderer.domElement);
function remakeOrbit() {
  camera.up.set(0, 1, 0).applyQuaternion(camera.quaternion);
  orbit.dispose();
  orbit = new OrbitControls(camera, renderer.domElement);
  orbit.enabled = mode === "orbit";
}
const fly = new SparkControls({ canvas: renderer.domElement });
// Spark moves 1 unit a second by default; our scenes are in the network's relative units.
fly.fpsMovement.moveSpeed = 0.3 * orbitDistance;
let mode = "orbit";

function showSide(k) {
  if (bare) return;
  const f = frames[k];
  document.getElementById("recorded").src = f.recorded ?? "";
  const cpu = state.water ? f.render : f.clean;
  document.getElementById("cpu").src = cpu ?? "";
  document.getElementById("which").textContent = state.water ? "through the water" : "restored J_GS";
}

function applyFrame() {
  const k = state.t;
  for (const mesh of dynamicMeshes.values()) mesh.visible = false;
  const dyn = state.showDynamic ? dynamicMesh(k) : null;
  if (dyn) dyn.visible = true;
  staticMesh.visible = state.showStatic;
  const f = frames[k];
  scene.background = state.water ? new THREE.Color().setRGB(...f.b_inf, THREE.SRGBColorSpace) : new THREE.Color(0, 0, 0);
  document.getElementById("time").value = String(k);
  document.getElementById("tlabel").textContent = `${k} / ${n - 1} (t = ${f.stamp.toFixed(2)} s)`;
}

// UI.
const sel = document.getElementById("camera");
frames.forEach((f, k) => sel.add(new Option(`${k} (${f.name})`, String(k))));
document.getElementById("time").max = String(n - 1);
document.getElementById("time").addEventListener("input", (e) => { state.t = clampFrame(Number(e.target.value)); applyFrame(); });
document.getElementById("play").addEventListener("click", (e) => {
  state.playing = !state.playing;
  e.target.textContent = state.playing ? "pause" : "play";
});
document.getElementById("water").addEventListener("change", (e) => { state.water = e.target.checked; applyFrame(); showSide(Number(sel.value)); });
document.getElementById("static").addEventListener("change", (e) => { state.showStatic = e.target.checked; applyFrame(); });
document.getElementById("dynamic").addEventListener("change", (e) => { state.showDynamic = e.target.checked; applyFrame(); });
document.getElementById("path").addEventListener("change", (e) => { pathGroup.visible = e.target.checked; });
document.getElementById("goto").addEventListener("click", () => {
  const k = clampFrame(Number(sel.value));
  state.t = k;
  applyFrame();
  goToCamera(k);
});
document.getElementById("controls").addEventListener("change", (e) => {
  mode = e.target.value;
  orbit.enabled = mode === "orbit";
});
document.getElementById("water").checked = state.water;

// Start at input camera `frame`.
sel.value = String(state.t);
applyFrame();
goToCamera(state.t);

let last = performance.now();
let sinceStep = 0;
let drawnKey = "";
// The splats' colours depend on the camera (SH, water) and the frame's medium: they are
// regenerated only when one of those changed.
function frameKey() {
  return [state.t, state.water, state.showStatic, state.showDynamic, ...camera.matrixWorld.elements].join(",");
}
function draw() {
  setWater(water.uniforms, camera, frames[state.t], state.water);
  const key = frameKey();
  if (key !== drawnKey) {
    drawnKey = key;
    staticMesh.updateVersion();
    for (const mesh of dynamicMeshes.values()) if (mesh.visible) mesh.updateVersion();
  }
  renderer.render(scene, camera);
}
renderer.setAnimationLoop((now) => {
  const dt = (now - last) / 1000;
  last = now;
  if (state.playing) {
    sinceStep += dt;
    if (sinceStep > 0.1) {
      sinceStep = 0;
      state.t = (state.t + 1) % n;
      applyFrame();
    }
  }
  if (!bare) {
    if (mode === "fly") fly.update(camera);
    else orbit.update();
  }
  draw();
});

// Ready once the scene (and the frame's dynamic set) has loaded and a few frames were drawn:
// the browser test waits for this before its screenshot.
const waits = [staticMesh.initialized];
const dyn0 = state.showDynamic ? dynamicMesh(state.t) : null;
if (dyn0) waits.push(dyn0.initialized);
// The page calls itself ready when its picture has settled: Spark generates and sorts the
// splats in workers some frames behind, more for a larger scene, so frames are drawn until
// every loaded splat is active in Spark's renderer, no sort is pending and three frames in a
// row give the same pixels (at least SETTLE_FRAMES, at most MAX_FRAMES). Pixels alone were
// not enough: a 32k-splat static set was still missing while three frames stayed the same.
const SETTLE_FRAMES = 4;
const MAX_FRAMES = 600;
const t0 = performance.now();
Promise.all(waits).then(async () => {
  console.log(`scene loaded in ${((performance.now() - t0) / 1000).toFixed(1)} s`);
  applyFrame();
  // Frames until the picture settles (above); with ui=off the loop then stops, so that a
  // screenshot reads a finished, still canvas.
  let previous = "";
  let same = 0;
  for (let i = 0; i < MAX_FRAMES; i++) {
    await new Promise((r) => requestAnimationFrame(r));
    const now = renderer.domElement.toDataURL("image/png");
    same = now === previous ? same + 1 : 0;
    previous = now;
    const loaded = [staticMesh, ...dynamicMeshes.values()]
      .filter((m) => m.visible)
      .reduce((a, m) => a + (m.packedSplats?.numSplats ?? 0), 0);
    const settled = spark.activeSplats >= loaded && !spark.sorting && !spark.sortDirty;
    if (i >= SETTLE_FRAMES && same >= 2 && settled) break;
  }
  if (bare) {
    renderer.setAnimationLoop(null);
    draw();
  }
  window.__nemosplatCanvas = () => renderer.domElement.toDataURL("image/png");
  status.textContent = `${manifest.name}: ${n} frames`;
  console.log(`ready in ${((performance.now() - t0) / 1000).toFixed(1)} s`);
  // What was drawn, for the browser test's log.
  window.__nemosplatInfo = {
    staticSplats: staticMesh.packedSplats?.numSplats ?? 0,
    dynamicSplats: dyn0?.packedSplats?.numSplats ?? 0,
  };
  window.__nemosplatReady = true;

}).catch((e) => {
  status.textContent = `failed: ${e}`;
  window.__nemosplatError = String(e);
});
