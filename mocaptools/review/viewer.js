// mocaptools review page: the solved face (glTF morph-target animation) over the stabilised captured markers,
// a residual strip chart with the flagged ranges, and the solve report's summary.
// State for scripts and tests: window.review (ready, frame, setFrame, play, pause); #frame=N opens at frame N.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const data = JSON.parse(document.getElementById('review-data').textContent);
const n = data.frames, rate = data.rate;
const review = window.review = { ready: false, frame: 0, playing: false, data, timings: { module: performance.now() } };
document.getElementById('title').textContent = data.title;
if (!data.virtual) for (const id of ['legend-virtual', 'show-solved-label']) document.getElementById(id).remove();

// -- scene ------------------------------------------------------------------------------------
const view = document.getElementById('view');
// multisampling only with a GPU: software WebGL (SwiftShader, headless) would spend a second on it
function softwareWebGL() {
  const gl = document.createElement('canvas').getContext('webgl2');
  if (!gl) return true;
  const info = gl.getExtension('WEBGL_debug_renderer_info');
  const name = info ? String(gl.getParameter(info.UNMASKED_RENDERER_WEBGL)) : '';
  gl.getExtension('WEBGL_lose_context')?.loseContext();
  return /swiftshader|llvmpipe|software/i.test(name);
}
const software = softwareWebGL();
review.software = software;
const renderer = new THREE.WebGLRenderer({ antialias: !software, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
renderer.setClearColor(0x20242a);
view.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.add(new THREE.HemisphereLight(0xffffff, 0x404040, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.8);
sun.position.set(0.4, 0.6, 1.0);
scene.add(sun);
const camera = new THREE.PerspectiveCamera(30, 1, 0.001, 100);
const controls = new OrbitControls(camera, renderer.domElement);
let dirty = true;
controls.addEventListener('change', () => { dirty = true; });

// decoding started while the page was parsed (decode.js): the promises are there
const [glbBuffer, markerBuffer] = await Promise.all([window.reviewDecoding['review-glb'], window.reviewDecoding['review-markers']]);
review.timings.decoded = performance.now();
const gltf = await new GLTFLoader().parseAsync(glbBuffer, '');
review.timings.parsed = performance.now();
scene.add(gltf.scene);
let face = null;
gltf.scene.traverse((o) => { if (!face && o.isMesh && o.morphTargetInfluences) face = o; });
if (!face) throw new Error('the glTF holds no mesh with morph targets');
face.geometry.computeVertexNormals();
face.material = new THREE.MeshLambertMaterial({ color: 0xd8b8a0 });
const mixer = new THREE.AnimationMixer(gltf.scene);
const clip = gltf.animations[0];
if (clip) {
  const action = mixer.clipAction(clip);
  action.setLoop(THREE.LoopOnce, 1);
  action.clampWhenFinished = true;
  action.play();
}

// -- markers ----------------------------------------------------------------------------------
const K = data.labels.length;
// int16 steps (K, 3, n) from each marker's median: position of marker k at frame f is markerAt(f, k)
const steps = new Int16Array(markerBuffer), mk = data.markers;
const markerAt = (f, k, out) => {
  const i = 3 * k * n + f;
  if (steps[i] === mk.missing) return false;
  out.set(mk.offset[3 * k] + steps[i] * mk.step, mk.offset[3 * k + 1] + steps[i + n] * mk.step,
    mk.offset[3 * k + 2] + steps[i + 2 * n] * mk.step);
  return true;
};
const box = new THREE.Box3().setFromObject(face);
const size = box.getSize(new THREE.Vector3());
const radius = Math.max(size.x, size.y, size.z) / 110;
const sphere = new THREE.SphereGeometry(radius, 14, 10);
const capturedMat = new THREE.MeshBasicMaterial({ color: 0xff8c1a });
const virtualMat = new THREE.MeshBasicMaterial({ color: 0x3fa9ff });
// one instanced mesh per kind (two draw calls, not one per marker: software WebGL pays per draw);
// markers.captured[k] / markers.virtual[k] hold each marker's position and whether it is seen
const markers = { captured: [], virtual: [] };
const meshes = { captured: new THREE.InstancedMesh(sphere, capturedMat, Math.max(K, 1)) };
meshes.captured.userData.kind = 'captured';
if (data.virtual) {
  meshes.solved = new THREE.InstancedMesh(sphere, virtualMat, Math.max(K, 1));
  meshes.solved.userData.kind = 'solved (virtual)';
}
for (const mesh of Object.values(meshes)) { mesh.frustumCulled = false; scene.add(mesh); }
for (let k = 0; k < K; k++) {
  markers.captured.push({ position: new THREE.Vector3(), visible: false });
  if (data.virtual) markers.virtual.push({ position: new THREE.Vector3(), visible: true });
}
const instance = new THREE.Matrix4();
function syncInstances(mesh, list, scale) {
  list.forEach((m, k) => {
    const s = m.visible ? scale : 0;
    mesh.setMatrixAt(k, instance.makeScale(s, s, s).setPosition(m.position));
  });
  mesh.instanceMatrix.needsUpdate = true;
  mesh.computeBoundingSphere();
}
// a line from each captured marker to its solved position: what the solve did not explain
const errorLines = new THREE.LineSegments(new THREE.BufferGeometry(), new THREE.LineBasicMaterial({ color: 0xff4d4d }));
errorLines.geometry.setAttribute('position', new THREE.BufferAttribute(new Float32Array(K * 6), 3));
errorLines.frustumCulled = false;
if (data.virtual) scene.add(errorLines);
const v0 = data.virtual ? Float32Array.from(data.virtual.neutral) : null;
const vD = data.virtual ? Float32Array.from(data.virtual.deltas) : null;

function placeMarkers(f) {
  for (let k = 0; k < K; k++) {
    const m = markers.captured[k];
    m.visible = markerAt(f, k, m.position);
  }
  syncInstances(meshes.captured, markers.captured, 1);
  if (!vD) return;
  const w = face.morphTargetInfluences, L = w.length, lines = errorLines.geometry.attributes.position.array;
  for (let k = 0; k < K; k++) {
    let x = v0[3 * k], y = v0[3 * k + 1], z = v0[3 * k + 2];
    for (let l = 0; l < L; l++) {
      const wl = w[l];
      if (wl === 0) continue;
      const j = (l * K + k) * 3;
      x += wl * vD[j]; y += wl * vD[j + 1]; z += wl * vD[j + 2];
    }
    markers.virtual[k].position.set(x, y, z);
    const c = markers.captured[k].position, seen = markers.captured[k].visible;
    lines.set(seen ? [c.x, c.y, c.z, x, y, z] : [x, y, z, x, y, z], 6 * k);
  }
  errorLines.geometry.attributes.position.needsUpdate = true;
  syncInstances(meshes.solved, markers.virtual, 0.7);
}

// -- camera framing ---------------------------------------------------------------------------
const frameBox = box.clone();
const p = new THREE.Vector3();
for (let f = 0; f < n; f += Math.max(1, Math.floor(n / 50))) {
  for (let k = 0; k < K; k++) if (markerAt(f, k, p)) frameBox.expandByPoint(p);
}
const centre = frameBox.getCenter(new THREE.Vector3());
const extent = frameBox.getSize(new THREE.Vector3());

function resize() {
  const w = view.clientWidth, h = view.clientHeight;
  renderer.setSize(w, h, false);
  camera.aspect = w / h;
  const fov = THREE.MathUtils.degToRad(camera.fov);
  const fitH = (extent.y * 1.08) / (2 * Math.tan(fov / 2));
  const fitW = (extent.x * 1.08) / (2 * Math.tan(fov / 2) * camera.aspect);
  if (!review.framed) {
    camera.position.set(centre.x, centre.y, centre.z + extent.z / 4 + Math.max(fitH, fitW));
    controls.target.copy(centre);
    review.framed = true;
  }
  camera.updateProjectionMatrix();
  controls.update();
  drawChart();
  dirty = true;
}

// -- controls ---------------------------------------------------------------------------------
const playBtn = document.getElementById('play');
const scrub = document.getElementById('scrub');
const clock = document.getElementById('clock');
scrub.max = String(Math.max(0, n - 1));
let playStart = 0, playFrom = 0;

function setFrame(f) {
  f = Math.max(0, Math.min(n - 1, Math.round(f)));
  review.frame = f;
  document.body.dataset.frame = String(f);
  mixer.setTime(f / rate);
  placeMarkers(f);
  scrub.value = String(f);
  const r = data.residual ? data.residual[f] : null;
  clock.textContent = `frame ${f} / ${n - 1} · ${(f / rate).toFixed(3)} s @ ${rate} Hz` +
    (r === null || r === undefined ? '' : ` · residual ${r.toFixed(2)} mm`);
  drawChart();
  dirty = true;
}
function play() {
  if (review.frame >= n - 1) setFrame(0);
  review.playing = true; playFrom = review.frame; playStart = performance.now();
  playBtn.textContent = 'Pause';
}
function pause() { review.playing = false; playBtn.textContent = 'Play'; }
function show(kind, on) {
  if (meshes[kind]) meshes[kind].layers.set(on ? 0 : 1);
  if (kind === 'solved') errorLines.layers.set(on ? 0 : 1);
  const box = document.getElementById(`show-${kind}`);
  if (box) box.checked = on;
  dirty = true;
}
for (const kind of data.virtual ? ['captured', 'solved'] : ['captured']) {
  document.getElementById(`show-${kind}`).addEventListener('change', (e) => show(kind, e.target.checked));
}
// where marker k is drawn, in CSS pixels of the page (null when hidden or missing)
function screenOf(kind, k) {
  const m = (kind === 'captured' ? markers.captured : markers.virtual)[k];
  if (!m || !m.visible) return null;
  const p = m.position.clone().project(camera), rect = renderer.domElement.getBoundingClientRect();
  return { x: rect.left + ((p.x + 1) / 2) * rect.width, y: rect.top + ((1 - p.y) / 2) * rect.height };
}
Object.assign(review, { setFrame, play, pause, show, screenOf });
playBtn.addEventListener('click', () => (review.playing ? pause() : play()));
scrub.addEventListener('input', () => { pause(); setFrame(Number(scrub.value)); });
window.addEventListener('keydown', (e) => {
  if (e.target.tagName === 'INPUT' && e.key !== ' ') return;
  if (e.key === ' ') { e.preventDefault(); review.playing ? pause() : play(); }
  if (e.key === 'ArrowRight') { pause(); setFrame(review.frame + 1); }
  if (e.key === 'ArrowLeft') { pause(); setFrame(review.frame - 1); }
});

// -- residual strip chart ---------------------------------------------------------------------
const chart = document.getElementById('chart');
const ctx = chart.getContext('2d');
const residual = data.residual;
let yMax = 1;
if (residual) {
  const finite = residual.filter((v) => v !== null).sort((a, b) => a - b);
  const p99 = finite.length ? finite[Math.floor(0.99 * (finite.length - 1))] : 1;
  yMax = Math.max(p99 * 1.25, (data.threshold || 0) * 1.5, 1e-3);
}
const xOf = (f, W) => (f / Math.max(1, n)) * W;

function drawChart() {
  const dpr = window.devicePixelRatio || 1;
  const W = chart.clientWidth * dpr, H = chart.clientHeight * dpr;
  if (chart.width !== W || chart.height !== H) { chart.width = W; chart.height = H; }
  ctx.fillStyle = '#15181c';
  ctx.fillRect(0, 0, W, H);
  ctx.fillStyle = 'rgba(255, 70, 70, 0.45)';
  for (const [a, b] of data.ranges) ctx.fillRect(xOf(a, W), 0, Math.max(2 * dpr, xOf(b, W) - xOf(a, W)), H);
  if (residual) {
    const y = (v) => H - (Math.min(v, yMax) / yMax) * (H - 4 * dpr) - 2 * dpr;
    ctx.strokeStyle = '#9fd36b';
    ctx.lineWidth = dpr;
    ctx.beginPath();
    const cols = Math.max(1, Math.floor(W));
    let pen = false;
    for (let c = 0; c < cols; c++) {
      const f0 = Math.floor((c / cols) * n), f1 = Math.max(f0 + 1, Math.floor(((c + 1) / cols) * n));
      let lo = Infinity, hi = -Infinity;
      for (let f = f0; f < f1 && f < n; f++) { const v = residual[f]; if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); } }
      if (hi < lo) { pen = false; continue; }
      if (pen) ctx.lineTo(c + 0.5, y(hi)); else ctx.moveTo(c + 0.5, y(hi));
      ctx.lineTo(c + 0.5, y(lo));
      pen = true;
    }
    ctx.stroke();
    if (data.threshold) {
      ctx.strokeStyle = 'rgba(255, 120, 120, 0.9)';
      ctx.setLineDash([4 * dpr, 4 * dpr]);
      ctx.beginPath(); ctx.moveTo(0, y(data.threshold)); ctx.lineTo(W, y(data.threshold)); ctx.stroke();
      ctx.setLineDash([]);
    }
    ctx.fillStyle = '#c8ccd2';
    ctx.font = `${11 * dpr}px sans-serif`;
    ctx.fillText(`residual, mm (0–${yMax.toFixed(2)})`, 4 * dpr, 13 * dpr);
  }
  if (!residual) {
    ctx.fillStyle = '#9aa3ad';
    ctx.font = `${12 * dpr}px sans-serif`;
    ctx.fillText('no residual: review with --report (or --layout) to see it per frame', 8 * dpr, H / 2);
  }
  ctx.strokeStyle = '#ffffff';
  ctx.lineWidth = dpr;
  const x = xOf(review.frame + 0.5, W);
  ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, H); ctx.stroke();
}

// A click inside (or within 3 px of) a flagged range jumps to its first frame; elsewhere it seeks there.
chart.addEventListener('click', (e) => {
  const rect = chart.getBoundingClientRect();
  const px = e.clientX - rect.left, W = rect.width;
  const f = (px / W) * n;
  const tol = (3 / W) * n;
  const hit = data.ranges.find(([a, b]) => f >= a - tol && f < b + tol);
  pause();
  setFrame(hit ? hit[0] : Math.floor(f));
});

// -- summary panel ----------------------------------------------------------------------------
const dl = document.getElementById('summary-list');
for (const [key, value] of Object.entries(data.summary)) {
  const dt = document.createElement('dt'); dt.textContent = key;
  const dd = document.createElement('dd'); dd.textContent = value;
  dl.append(dt, dd);
}
const list = document.getElementById('ranges');
document.getElementById('ranges-count').textContent = String(data.ranges.length);
for (const [a, b] of data.ranges.slice(0, 200)) {
  const li = document.createElement('li');
  const link = document.createElement('a');
  link.href = `#frame=${a}`;
  link.textContent = `frames ${a}–${b - 1} (${(a / rate).toFixed(2)} s, ${b - a} fr.)`;
  li.append(link);
  list.append(li);
}
function hashFrame() {
  const m = /frame=(\d+)/.exec(location.hash);
  return m ? Number(m[1]) : null;
}
for (const kind of ['captured', 'solved']) if (new RegExp(`${kind}=0`).test(location.hash)) show(kind, false);
window.addEventListener('hashchange', () => { const f = hashFrame(); if (f !== null) { pause(); setFrame(f); } });

// -- hover labels -----------------------------------------------------------------------------
const tip = document.getElementById('tip');
const ray = new THREE.Raycaster();
const pointer = new THREE.Vector2();
renderer.domElement.addEventListener('pointermove', (e) => {
  const rect = renderer.domElement.getBoundingClientRect();
  pointer.set(((e.clientX - rect.left) / rect.width) * 2 - 1, -((e.clientY - rect.top) / rect.height) * 2 + 1);
  ray.setFromCamera(pointer, camera);
  const hits = ray.intersectObjects(Object.values(meshes).filter((m) => m.layers.test(camera.layers)), false);
  if (!hits.length || hits[0].instanceId >= K) { tip.hidden = true; return; }
  const k = hits[0].instanceId, kind = hits[0].object.userData.kind;
  let text = `${data.labels[k]} — ${kind}`;
  if (markers.virtual.length && markers.captured[k].visible) {
    text += ` · ${(markers.captured[k].position.distanceTo(markers.virtual[k].position) * 1000).toFixed(2)} mm captured ↔ solved`;
  }
  tip.textContent = text;
  tip.style.left = `${e.clientX + 12}px`;
  tip.style.top = `${e.clientY + 12}px`;
  tip.hidden = false;
});
renderer.domElement.addEventListener('pointerleave', () => { tip.hidden = true; });

// -- loop -------------------------------------------------------------------------------------
window.addEventListener('resize', resize);
review.timings.setup = performance.now();
resize();
setFrame(hashFrame() ?? 0);
function loop(now) {
  if (review.playing) {
    const f = playFrom + Math.floor(((now - playStart) / 1000) * rate);
    if (f >= n - 1) { setFrame(n - 1); pause(); } else if (f !== review.frame) setFrame(f);
  }
  if (dirty) { renderer.render(scene, camera); dirty = false; }
  requestAnimationFrame(loop);
}
review.timings.framed = performance.now();
renderer.render(scene, camera);
dirty = false;
review.loadMs = review.timings.drawn = performance.now();
review.ready = true;
document.body.dataset.ready = '1';
requestAnimationFrame(loop);
