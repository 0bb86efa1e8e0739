// The stage page: the creature's skinned mesh posed live from DOF values, the performer's
// skeleton beside it, a HUD. Fed by the stage service's WebSocket (services/stage/node.py).
//
// Query options:
//   ?hud=0          start with the HUD hidden (key h toggles it)
//   ?transparent=1  transparent background (alpha canvas, no scene background, no floor grid
//                   unless ?grid=1): OBS sources
//   ?skeleton=0     no performer skeleton        ?grid=0/1 floor grid off/on
//   ?legend=0       no legend in the HUD
//   ?aa=0           no antialiasing (faster in software rendering)
//   ?ws=URL         another relay (default: this server's /ws)
//   ?log=N          keep the last N applied poses' timings in stageStats.poseLog (default 5000)
//   ?camera=1       show the camera view from the start (key v toggles it)
// Keys: h HUD, f fullscreen, s skeleton, v camera view, c next creature (several stages). Mouse:
// orbit camera (OrbitControls).
//
// The camera view (a webcam capture only): a small thumbnail of what the camera sees with the
// 2-D landmarks MediaPipe found drawn over it, so a performer sees that they are tracked. While
// it is shown the page polls POST /api/camera (one request at a time, every CAMERA_POLL_MS); the
// webcam worker makes thumbnails only while asked (a few per second, services/stage/camera.py),
// so a page without the view costs the pose path nothing. stageStats.camera counts what arrived.
//
// The performer's skeleton stands beside the creature (on its +x side, clear of its bounding
// box), scaled to about 0.85 of the creature's height (a 1.75 m person; never below life size),
// feet on the floor; stage.skeletonInfo() reports its placement.
//
// One creature per stage service: a stack with several creatures runs one stage service per
// creature (each with its own namespace and port; docs in services/stage/node.py). The page asks
// its stage for the stack's stages (GET /api/stages, again every few seconds) and, when there is
// more than one, shows a creature selector in the HUD (key c: the next one); choosing opens the
// other stage's URL (its access token included) with this page's query options (?transparent=1,
// ?hud=0, ...; not ?ws, ?clock or ?token, which belong to this stage).
//
// Clocks: every time in stageStats.poseLog is in the stage service's CLOCK_MONOTONIC
// milliseconds: performance.now() + clockOffsetMs, the offset estimated by ping/pong with the
// service by clock-worker.js (the lowest-round-trip sample of the recent ones; error <= rtt/2).
//
// For tests and for design sessions this module exposes:
//   window.stageStats  counters and timings (posesApplied, lastSeq, fps, connected, ...)
//   window.stage       a small API: applyPose, applyCreatureValues, playClip, stopClip,
//                      countdown, prompt, setLive, setHud, cameraInfo (see the bottom).
// The same operations arrive from the service as {"type": "control", "op": ...} messages
// (POST /api/control), and the page reports what it did as {"type": "event"} messages.

import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const params = new URLSearchParams(location.search);

function softwareRenderer() {
  try {
    const gl = document.createElement('canvas').getContext('webgl2');
    if (!gl) return true;
    const info = gl.getExtension('WEBGL_debug_renderer_info');
    const name = info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
    gl.getExtension('WEBGL_lose_context')?.loseContext();
    return /swiftshader|llvmpipe|softpipe|software/i.test(String(name));
  } catch (e) {
    return true;
  }
}
const opt = {
  hud: params.get('hud') !== '0',
  transparent: params.get('transparent') === '1',
  skeleton: params.get('skeleton') !== '0',
  // The floor grid: on, except in transparent mode (a grid over an OBS scene is clutter).
  grid: params.has('grid') ? params.get('grid') !== '0' : params.get('transparent') !== '1',
  legend: params.get('legend') !== '0',
  // Antialiasing: on, except in software rendering (SwiftShader, llvmpipe), where it roughly
  // halves the frame rate; ?aa=0/1 decides explicitly.
  aa: params.has('aa') ? params.get('aa') !== '0' : !softwareRenderer(),
  ws: params.get('ws') || `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws`,
  logSize: parseInt(params.get('log') || '5000', 10),
  camera: params.get('camera') === '1',
};

// The 15 performer joints (puppetry/human.py order) and their parents.
const HUMAN_PARENT = [1, 8, 1, 1, 2, 3, 4, 5, -1, 8, 8, 9, 10, 11, 12];
const LEFT_FOOT = 13, RIGHT_FOOT = 14, TORSO = 8;

const stats = {
  ready: false, error: null, renderer: '', webgl2: false,
  creature: '', dofSet: '',
  connected: false, connects: 0, reconnects: 0, messages: 0,
  posesReceived: 0, posesApplied: 0, lastSeq: -1, lastAppliedSeq: -1, wrongRig: 0,
  skeletonsReceived: 0, skeletonsApplied: 0, lastSkeletonSeq: -1,
  statesReceived: 0, lastStateSeq: -1, activeClass: null, weight: 0,
  fps: 0, frames: 0,
  latencyMs: null, stageLatencyMs: null, clockOffsetMs: null, rttMs: null,
  clip: null, live: true, grid: false, calibrating: null, calibratedAs: null,
  stages: [],  // the stack's stage services (GET /api/stages): {name, creature, url, current}
  // The camera view: polls made, thumbnails drawn, the last one's frame index, landmarks drawn
  // (visibility >= 0.5), its age when it arrived (ms), and why there is none (or null).
  camera: { shown: false, polls: 0, drawn: 0, lastIndex: -1, landmarks: 0, ageMs: null, why: null },
  poseLog: [],  // {seq, src, rx, relay, arrive, apply, drawn}: stage-clock ms
};
window.stageStats = stats;

const $ = (id) => document.getElementById(id);
function showMessage(text) { const m = $('message'); m.textContent = text; m.hidden = !text; }

// -- renderer, scene, camera ---------------------------------------------------------------------

let renderer;
try {
  renderer = new THREE.WebGLRenderer({ antialias: opt.aa, alpha: opt.transparent });
} catch (err) {
  stats.error = `WebGL unavailable: ${err.message || err}`;
  showMessage(stats.error);
  throw err;
}
renderer.setPixelRatio(window.devicePixelRatio || 1);
renderer.setSize(window.innerWidth, window.innerHeight);
$('view').appendChild(renderer.domElement);
{
  const gl = renderer.getContext();
  stats.webgl2 = typeof WebGL2RenderingContext !== 'undefined' && gl instanceof WebGL2RenderingContext;
  const info = gl.getExtension('WEBGL_debug_renderer_info');
  stats.renderer = info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
  stats.antialias = opt.aa;
}

const scene = new THREE.Scene();
if (opt.transparent) {
  document.documentElement.classList.add('transparent');
  renderer.setClearColor(0x000000, 0);
} else {
  scene.background = new THREE.Color(0x1d2127);
}
scene.add(new THREE.HemisphereLight(0xffffff, 0x404040, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 2.0);
sun.position.set(4, 10, 7);
scene.add(sun);

const camera = new THREE.PerspectiveCamera(40, window.innerWidth / window.innerHeight, 0.05, 500);
const controls = new OrbitControls(camera, renderer.domElement);
controls.enableDamping = false;  // a still camera between inputs (reproducible screenshots)

window.addEventListener('resize', () => {
  camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight);
});

// -- HUD and keys ---------------------------------------------------------------------------------

const hud = $('hud');
function setHud(on) { hud.classList.toggle('hidden', !on); }
setHud(opt.hud);
$('hud-legend').hidden = !opt.legend;

window.addEventListener('keydown', (e) => {
  if (e.key === 'h') setHud(hud.classList.contains('hidden'));
  else if (e.key === 'f') {
    if (document.fullscreenElement) document.exitFullscreen();
    else document.documentElement.requestFullscreen().catch(() => {});
  } else if (e.key === 's') skelGroup.visible = !skelGroup.visible;
  else if (e.key === 'v') setCamera(!stats.camera.shown);
  else if (e.key === 'c' && stats.stages.length > 1) {
    const i = stats.stages.findIndex((st) => st.current);
    switchStage(stats.stages[(i + 1) % stats.stages.length].name);
  }
});

// -- the stack's other stages (one creature each) -------------------------------------------------

// Options that belong to this stage's page, not to the one switched to.
const OWN_PARAMS = new Set(['token', 'ws', 'clock']);

function stageUrl(st) {
  const u = new URL(st.url, location.href);
  for (const [k, v] of params) if (!OWN_PARAMS.has(k) && !u.searchParams.has(k)) u.searchParams.set(k, v);
  return u.toString();
}

function switchStage(name) {
  const st = stats.stages.find((s) => s.name === name);
  if (!st || st.current) return false;
  location.assign(stageUrl(st));
  return true;
}

function showStages(list, force = false) {
  const box = $('hud-stages');
  const sel = $('hud-stage-select');
  if (!force && JSON.stringify(list) === JSON.stringify(stats.stages)) return;
  stats.stages = list;
  box.hidden = list.length < 2;
  sel.innerHTML = '';
  for (const st of list) {
    const o = document.createElement('option');
    o.value = st.name;
    o.textContent = st.creature && st.creature !== st.name ? `${st.creature} (${st.name})` : st.name;
    o.selected = !!st.current;
    sel.appendChild(o);
  }
}

async function refreshStages() {
  try {
    const r = await fetch('/api/stages', { cache: 'no-store' });
    if (r.ok) {
      const list = await r.json();
      if (Array.isArray(list)) showStages(list);
    }
  } catch (e) { /* the stage is restarting: the next poll tells */ }
}
$('hud-stage-select').addEventListener('change', (e) => {
  if (!switchStage(e.target.value)) showStages(stats.stages, true);
});

let queueBars = [];
function updateQueues(state) {
  const box = $('hud-queues');
  if (queueBars.length !== state.classes.length) {
    box.innerHTML = '';
    queueBars = state.classes.map((name) => {
      const row = document.createElement('div');
      row.className = 'row small';
      row.innerHTML = `<span></span><div class="bar"><div class="fill"></div></div>`;
      row.firstChild.textContent = name;
      box.appendChild(row);
      return row.querySelector('.fill');
    });
  }
  state.fill.forEach((v, i) => {
    queueBars[i].style.width = `${Math.round(Math.max(0, Math.min(1, v)) * 100)}%`;
    queueBars[i].classList.toggle('active', i === state.active);
  });
  stats.activeClass = state.active >= 0 ? state.classes[state.active] : null;
  stats.weight = state.weight;
  $('hud-active').textContent = stats.activeClass || 'none';
  $('hud-w').textContent = state.weight.toFixed(2);
  $('hud-wbar').style.width = `${Math.round(state.weight * 100)}%`;
  // Rest-pose tuning (classify.state calibrating / calibrated_as; absent from old publishers).
  const calibrating = !!state.calibrating;
  const as = state.calibrated_as || '';
  stats.calibrating = calibrating;
  stats.calibratedAs = as;
  const cal = $('hud-cal');
  if (calibrating) {
    cal.textContent = as ? `calibrating\u2026 stand still (now: ${as})` : 'calibrating\u2026 stand still for a second';
    cal.className = 'row small warn';
  } else if (as) {
    cal.textContent = `calibrated as ${as}`;
    cal.className = 'row small ok';
  } else {
    cal.textContent = "not calibrated (designer's rest pose)";
    cal.className = 'row small dim';
  }
}

// -- the camera view -----------------------------------------------------------------------------------

const CAMERA_POLL_MS = 200;
// BlazePose's 33 landmarks: the lines between them (face, arms and hands, trunk, legs and feet).
const LM_EDGES = [[0, 1], [1, 2], [2, 3], [3, 7], [0, 4], [4, 5], [5, 6], [6, 8], [9, 10],
  [11, 12], [11, 13], [13, 15], [15, 17], [15, 19], [15, 21], [17, 19], [12, 14], [14, 16], [16, 18],
  [16, 20], [16, 22], [18, 20], [11, 23], [12, 24], [23, 24], [23, 25], [25, 27], [27, 29], [29, 31],
  [27, 31], [24, 26], [26, 28], [28, 30], [30, 32], [28, 32]];
const LM_COLOR = '#33ff66';  // visible landmarks and the lines between them
const LM_DIM = 'rgba(255, 120, 100, 0.8)';  // landmarks MediaPipe thinks hidden (visibility < 0.5)
let cameraTimer = null;
let cameraBusy = false;
let cameraLast = null;  // the last record drawn (without its JPEG)

function setCamera(on) {
  stats.camera.shown = !!on;
  $('camera').hidden = !on;
  clearTimeout(cameraTimer);
  if (on && !cameraBusy) pollCamera();
}

function drawCamera(rec, img) {
  const cv = $('camera-canvas');
  const k = 2;  // canvas pixels per thumbnail pixel: crisp lines on the small view
  cv.width = rec.thumb_width * k;
  cv.height = rec.thumb_height * k;
  const g = cv.getContext('2d');
  g.drawImage(img, 0, 0, cv.width, cv.height);
  const lm = rec.landmarks;
  const pt = (i) => [lm[i][0] * cv.width, lm[i][1] * cv.height];
  const vis = (i) => lm[i][2] >= 0.5;
  g.lineWidth = 3;
  g.strokeStyle = LM_COLOR;
  for (const [a, b] of LM_EDGES) {
    if (!lm.length || !vis(a) || !vis(b)) continue;
    const [ax, ay] = pt(a);
    const [bx, by] = pt(b);
    g.beginPath();
    g.moveTo(ax, ay);
    g.lineTo(bx, by);
    g.stroke();
  }
  let shown = 0;
  for (let i = 0; i < lm.length; i++) {
    const [x, y] = pt(i);
    g.fillStyle = vis(i) ? LM_COLOR : LM_DIM;
    g.beginPath();
    g.arc(x, y, 4, 0, 2 * Math.PI);
    g.fill();
    if (vis(i)) shown++;
  }
  stats.camera.landmarks = shown;
}

async function pollCamera() {
  if (!stats.camera.shown) return;
  cameraBusy = true;
  try {
    const r = await fetch('/api/camera', {
      method: 'POST', headers: { 'Content-Type': 'application/json' }, body: '{}', cache: 'no-store',
    });
    stats.camera.polls++;
    const rec = r.ok ? await r.json() : { ok: false, why: `stage answered ${r.status}` };
    if (!rec.ok) {
      stats.camera.why = rec.why || 'no camera image';
      $('camera-note').textContent = stats.camera.why;
    } else if (rec.index !== stats.camera.lastIndex || rec.grab_ns !== cameraLast?.grab_ns) {
      const img = new Image();
      img.src = `data:image/jpeg;base64,${rec.jpeg}`;
      await img.decode();
      drawCamera(rec, img);
      const { jpeg, ...meta } = rec;
      cameraLast = meta;
      stats.camera.drawn++;
      stats.camera.lastIndex = rec.index;
      stats.camera.ageMs = rec.age_ms;
      stats.camera.why = rec.found ? null : 'nobody found in the camera image';
      $('camera-note').textContent = rec.found
        ? `tracked: ${stats.camera.landmarks} of 33 landmarks visible` : 'nobody found';
    }
  } catch (e) {
    stats.camera.why = `camera view: ${e.message || e}`;
  } finally {
    cameraBusy = false;
    if (stats.camera.shown) cameraTimer = setTimeout(pollCamera, CAMERA_POLL_MS);
  }
}

// -- the creature -----------------------------------------------------------------------------------

let desc = null;
let bones = [];
let restLocal = [];
let dofs = [];
let jointDofs = [];  // [jointIndex, [dof indices in creature order]]
let restValues = [];
const _m = new THREE.Matrix4();
const _d = new THREE.Matrix4();

// local = rest_local * D_1 * D_2 ... per joint, D a rotation about the unit axis by
// (value - rest) or a translation by (value - rest) * axis: Creature.local_transforms exactly.
function applyCreatureValues(values) {
  for (const [j, list] of jointDofs) {
    _m.copy(restLocal[j]);
    for (const i of list) {
      const d = dofs[i];
      const off = values[i] - d.rest;
      if (d.kind === 'rot') _d.makeRotationAxis(d.unit, off);
      else _d.makeTranslation(d.axis[0] * off, d.axis[1] * off, d.axis[2] * off);
      _m.multiply(_d);
    }
    _m.decompose(bones[j].position, bones[j].quaternion, bones[j].scale);
  }
}

function poseToCreature(values) {
  const out = restValues.slice();
  for (let i = 0; i < dofs.length; i++) {
    const k = dofs[i].pose_index;
    if (k >= 0 && k < values.length) out[i] = values[k];
  }
  return out;
}

function applyPose(values) { applyCreatureValues(poseToCreature(values)); }

// -- the performer's skeleton -------------------------------------------------------------------------

const skelGroup = new THREE.Group();
skelGroup.visible = opt.skeleton;
scene.add(skelGroup);
// skelRoot holds the skeleton in performer metres (torso over its origin, feet at y = 0);
// frameCamera() places and scales it beside the creature.
const skelRoot = new THREE.Group();
skelGroup.add(skelRoot);
const skel = { scale: 1, anchor: new THREE.Vector3() };
const jointMat = new THREE.MeshStandardMaterial({ color: 0x66ccff, roughness: 0.5 });
const lowMat = new THREE.MeshStandardMaterial({ color: 0xff6655, roughness: 0.5 });
const boneMat = new THREE.MeshStandardMaterial({ color: 0xddeeff, roughness: 0.6 });
// Outlines: dark back-face hulls a little larger than each joint and bone, so the skeleton
// stays visible on light backgrounds (an OBS scene, a white wall) as on the dark stage.
const outlineMat = new THREE.MeshBasicMaterial({ color: 0x0b0d10, side: THREE.BackSide });
const jointMeshes = [];
const boneMeshes = [];  // [bone, outline, child joint, parent joint]
{
  const g = new THREE.SphereGeometry(0.045, 16, 10);
  for (let i = 0; i < 15; i++) {
    const sph = new THREE.Mesh(g, jointMat);
    const hull = new THREE.Mesh(g, outlineMat);
    hull.scale.setScalar(1.4);
    sph.add(hull);
    sph.visible = false;
    jointMeshes.push(sph);
    skelRoot.add(sph);
  }
  // A unit cylinder along +y from 0 to 1: scaled to each bone's length per frame.
  const cyl = new THREE.CylinderGeometry(0.022, 0.022, 1, 10, 1).translate(0, 0.5, 0);
  for (let i = 0; i < 15; i++) {
    const par = HUMAN_PARENT[i];
    if (par < 0) continue;
    const bone = new THREE.Mesh(cyl, boneMat);
    const hull = new THREE.Mesh(cyl, outlineMat);
    hull.scale.set(1.8, 1, 1.8);
    bone.add(hull);
    bone.visible = false;
    skelRoot.add(bone);
    boneMeshes.push([bone, i, par]);
  }
}
let floorY = null;
const _up = new THREE.Vector3(0, 1, 0);
const _a = new THREE.Vector3();
const _b = new THREE.Vector3();

// Performer space (puppetry/human.py: y up, performer facing the sensor along -z) turned 180
// degrees about y so the performer faces +z like the creatures, torso over skelRoot's origin,
// feet on the floor (the lowest foot height seen so far).
function applySkeleton(sk) {
  const p = sk.pos;
  const footY = Math.min(p[3 * LEFT_FOOT + 1], p[3 * RIGHT_FOOT + 1]);
  floorY = floorY === null ? footY : Math.min(floorY, footY);
  const tx = p[3 * TORSO], tz = p[3 * TORSO + 2];
  for (let i = 0; i < 15; i++) {
    jointMeshes[i].position.set(-(p[3 * i] - tx), p[3 * i + 1] - floorY, -(p[3 * i + 2] - tz));
    jointMeshes[i].material = sk.conf[i] < 0.5 ? lowMat : jointMat;
    jointMeshes[i].visible = true;
  }
  for (const [bone, i, par] of boneMeshes) {
    _a.copy(jointMeshes[par].position);
    _b.copy(jointMeshes[i].position).sub(_a);
    const len = _b.length();
    bone.position.copy(_a);
    if (len > 1e-6) bone.quaternion.setFromUnitVectors(_up, _b.multiplyScalar(1 / len));
    bone.scale.set(1, Math.max(len, 1e-6), 1);
    bone.visible = true;
  }
}

// Where the skeleton stands relative to the creature (for tests and tools): world positions.
function skeletonInfo() {
  skelGroup.updateMatrixWorld(true);
  const box = new THREE.Box3();
  let any = false;
  for (const m of jointMeshes) {
    if (!m.visible) continue;
    box.expandByPoint(m.getWorldPosition(new THREE.Vector3()));
    any = true;
  }
  const b = desc ? desc.bounds : null;
  return {
    scale: skel.scale,
    anchor: skel.anchor.toArray(),
    torso: jointMeshes[TORSO].getWorldPosition(new THREE.Vector3()).toArray(),
    joints: any ? { min: box.min.toArray(), max: box.max.toArray() } : null,
    creature: b ? { min: b.min.slice(), max: b.max.slice() } : null,
    visible: skelGroup.visible,
  };
}

// -- clock offset to the stage service ----------------------------------------------------------------

// The handshake runs in a worker (clock-worker.js): the main thread is busy rendering, and a
// pong waiting behind a frame would bias the estimate by up to a frame time.
{
  const clockUrl = params.get('clock') || opt.ws.replace(/\/ws(\?.*)?$/, '/clock');
  const worker = new Worker('/app/clock-worker.js');
  worker.onmessage = (ev) => {
    stats.clockOffsetMs = ev.data.offsetEpochMs + performance.timeOrigin;
    stats.rttMs = ev.data.rttMs;
  };
  worker.postMessage({ url: clockUrl });
}
const serverNow = () => (stats.clockOffsetMs === null ? null : performance.now() + stats.clockOffsetMs);

// -- the WebSocket, reconnecting with backoff -------------------------------------------------------

let ws = null;
let attempt = 0;
let latestPose = null;
let latestSkel = null;

function send(obj) { if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj)); }
function reportEvent(name, extra = {}) { send({ type: 'event', event: name, t_server_ms: serverNow(), ...extra }); }

function connect() {
  ws = new WebSocket(opt.ws);
  ws.onopen = () => {
    attempt = 0;
    stats.connected = true;
    if (stats.connects++ > 0) stats.reconnects++;
    $('hud-conn').textContent = 'live';
    $('hud-conn').className = 'ok';
  };
  ws.onclose = () => {
    stats.connected = false;
    $('hud-conn').textContent = 'reconnecting';
    $('hud-conn').className = 'bad';
    const delay = Math.min(3000, 150 * 2 ** attempt) * (0.75 + 0.5 * Math.random());
    attempt++;
    setTimeout(connect, delay);
  };
  ws.onerror = () => {};  // onclose follows and reconnects
  ws.onmessage = (ev) => {
    if (typeof ev.data !== 'string') return;
    const arrive = performance.now();
    const msg = JSON.parse(ev.data);
    stats.messages++;
    if (msg.type === 'frame') onFrame(msg, arrive);
    else if (msg.type === 'hello') {
      // A restarted service with another rig: start over with its creature.
      if (desc && msg.dof_set !== desc.dof_set) location.reload();
    } else if (msg.type === 'control') onControl(msg);
  };
}

function onFrame(msg, arrive) {
  const fr = msg.frame;
  if (msg.topic === 'creature.pose') {
    stats.posesReceived++;
    if (desc && fr.dof_set !== desc.dof_set) { stats.wrongRig++; return; }
    stats.lastSeq = fr.seq;
    latestPose = { fr, msg, arrive };
  } else if (msg.topic === 'capture.skeleton') {
    stats.skeletonsReceived++;
    stats.lastSkeletonSeq = fr.seq;
    latestSkel = fr;
  } else if (msg.topic === 'classify.state') {
    stats.statesReceived++;
    stats.lastStateSeq = fr.seq;
    updateQueues(fr);
  }
}

// -- clips, countdown, prompt (design sessions) ---------------------------------------------------------

const clipCache = new Map();
let clip = null;  // {name, fps, values, start, loop, speed, resolve}

async function playClip(name, { loop = false, speed = 1.0 } = {}) {
  stopClip();
  if (!clipCache.has(name)) {
    const r = await fetch(`/clips/${encodeURIComponent(name)}.json`);
    if (!r.ok) throw new Error(`no clip ${name}: ${await r.text()}`);
    clipCache.set(name, await r.json());
  }
  const c = clipCache.get(name);
  return new Promise((resolve) => {
    clip = { name, fps: c.fps, values: c.values, start: performance.now(), loop, speed, resolve };
    stats.clip = name;
    reportEvent('clip_start', { clip: name, frames: c.values.length, fps: c.fps, speed, loop });
  });
}

function stopClip() {
  if (!clip) return;
  const c = clip;
  clip = null;
  stats.clip = null;
  reportEvent('clip_end', { clip: c.name, stopped: true });
  c.resolve(false);
}

function clipFrame(now) {
  const idx = Math.floor(((now - clip.start) / 1000) * clip.fps * clip.speed);
  const n = clip.values.length;
  if (idx >= n && !clip.loop) {
    const c = clip;
    applyCreatureValues(c.values[n - 1]);
    clip = null;
    stats.clip = null;
    reportEvent('clip_end', { clip: c.name, stopped: false });
    c.resolve(true);
    return;
  }
  applyCreatureValues(clip.values[((idx % n) + n) % n]);
}

let countdownTimer = null;
function countdown(seconds, text = '') {
  clearInterval(countdownTimer);
  const box = $('countdown');
  const end = performance.now() + seconds * 1000;
  prompt(text || null);
  box.hidden = false;
  return new Promise((resolve) => {
    const step = () => {
      const left = (end - performance.now()) / 1000;
      if (left <= 0) {
        clearInterval(countdownTimer);
        box.hidden = true;
        reportEvent('countdown_end', {});
        resolve();
        return;
      }
      box.textContent = String(Math.ceil(left));
    };
    step();
    countdownTimer = setInterval(step, 50);
  });
}

function prompt(text) {
  const box = $('prompt');
  box.textContent = text || '';
  box.hidden = !text;
}

function setLive(on) { stats.live = !!on; }

function onControl(msg) {
  const op = msg.op;
  if (op === 'play_clip') playClip(msg.name, { loop: !!msg.loop, speed: msg.speed || 1.0 }).catch((e) => reportEvent('error', { message: String(e) }));
  else if (op === 'stop_clip') stopClip();
  else if (op === 'countdown') countdown(msg.seconds || 3, msg.text || '');
  else if (op === 'prompt') prompt(msg.text || null);
  else if (op === 'live') setLive(msg.on !== false);
  else if (op === 'hud') setHud(msg.on !== false);
  else if (op === 'camera') setCamera(msg.on !== false);
  else if (op === 'reload') location.reload();
}

// -- the frame loop -------------------------------------------------------------------------------

let fpsFrames = 0;
let fpsStart = performance.now();
const recentLat = [];

function logPose(entry) {
  stats.poseLog.push(entry);
  if (stats.poseLog.length > opt.logSize * 1.25) stats.poseLog.splice(0, stats.poseLog.length - opt.logSize);
}

function frame(now) {
  requestAnimationFrame(frame);
  let applied = null;
  if (clip) clipFrame(now);
  if (latestPose) {
    const p = latestPose;
    latestPose = null;
    if (!clip && stats.live) {
      applyPose(p.fr.values);
      stats.posesApplied++;
      stats.lastAppliedSeq = p.fr.seq;
      const off = stats.clockOffsetMs;
      applied = {
        seq: p.fr.seq,
        src: p.fr.src_t_ns / 1e6,
        rx: p.msg.rx_ns / 1e6,
        relay: p.msg.relay_ns / 1e6,
        arrive: off === null ? null : p.arrive + off,
        apply: off === null ? null : performance.now() + off,
        drawn: null,
      };
      stats.stageLatencyMs = p.msg.lat_ms;
      if (applied.apply !== null && p.fr.src_t_ns) {
        recentLat.push(applied.apply - applied.src);
        if (recentLat.length > 30) recentLat.shift();
        stats.latencyMs = [...recentLat].sort((a, b) => a - b)[recentLat.length >> 1];
      }
    }
  }
  if (latestSkel) {
    applySkeleton(latestSkel);
    stats.skeletonsApplied++;
    latestSkel = null;
  }
  renderer.render(scene, camera);
  stats.frames++;
  if (applied) {
    if (applied.apply !== null) applied.drawn = performance.now() + stats.clockOffsetMs;
    logPose(applied);
  }
  fpsFrames++;
  if (now - fpsStart >= 500) {
    stats.fps = (fpsFrames * 1000) / (now - fpsStart);
    fpsFrames = 0;
    fpsStart = now;
    $('hud-fps').textContent = stats.fps.toFixed(0);
    $('hud-lat').textContent = stats.latencyMs === null ? '-' : stats.latencyMs.toFixed(1);
    $('hud-slat').textContent = stats.stageLatencyMs === null ? '-' : stats.stageLatencyMs.toFixed(1);
    $('hud-seq').textContent = String(stats.lastAppliedSeq);
  }
}

// -- start --------------------------------------------------------------------------------------------

//: Nominal performer height (m) for the skeleton's scale; the skeleton's reach either side
//: of its torso (arms out) in performer metres.
const PERFORMER_HEIGHT = 1.75;
const PERFORMER_REACH = 0.9;

function frameCamera() {
  const b = desc.bounds;
  const box = new THREE.Box3(new THREE.Vector3(...b.min), new THREE.Vector3(...b.max));
  const size = box.getSize(new THREE.Vector3());
  // The performer stands beside the creature (on its +x side, i.e. the creature's left), as
  // tall as most of it (readable next to a 4 m mammoth, never shrunk below life size), clear
  // of its bounding box by a margin, feet on the creature's floor.
  const s = Math.max(1, (0.85 * size.y) / PERFORMER_HEIGHT);
  const floor = Math.min(0, b.min[1]);
  skel.scale = s;
  skel.anchor.set(box.max.x + PERFORMER_REACH * s + 0.1 * size.x, floor, (box.min.z + box.max.z) / 2);
  skelRoot.scale.setScalar(s);
  skelRoot.position.copy(skel.anchor);
  if (opt.skeleton) {
    const a = skel.anchor;
    box.expandByPoint(new THREE.Vector3(a.x + PERFORMER_REACH * s, a.y + 1.05 * PERFORMER_HEIGHT * s, a.z + 0.4 * s));
    box.expandByPoint(new THREE.Vector3(a.x - PERFORMER_REACH * s, a.y, a.z - 0.4 * s));
  }
  const center = box.getCenter(new THREE.Vector3());
  const radius = box.getSize(new THREE.Vector3()).length() / 2;
  const dist = radius / Math.sin(THREE.MathUtils.degToRad(camera.fov / 2)) * 0.85;
  const dir = new THREE.Vector3(0.55, 0.3, 1).normalize();
  camera.position.copy(center).addScaledVector(dir, dist);
  camera.near = dist / 100;
  camera.far = dist * 10;
  camera.updateProjectionMatrix();
  controls.target.copy(center);
  controls.update();
  if (opt.grid) {
    const span = Math.ceil(Math.max(size.x, size.z, box.max.x - box.min.x) * 2);
    const grid = new THREE.GridHelper(span, span * 2, 0x556070, 0x3a424d);
    grid.position.set(center.x, Math.min(0, b.min[1]), center.z);
    scene.add(grid);
  }
  stats.grid = opt.grid;
}

async function init() {
  const r = await fetch('/creature.json');
  desc = await r.json();
  const gltf = await new GLTFLoader().loadAsync('/creature.glb');
  scene.add(gltf.scene);
  let skinned = null;
  gltf.scene.traverse((o) => { if (o.isSkinnedMesh && !skinned) skinned = o; });
  if (!skinned) throw new Error('creature.glb has no skinned mesh');
  skinned.frustumCulled = false;  // the rest-pose bounds say nothing about a posed creature
  // save_creature_glb writes skin.joints = [0..J-1]: bone k is the description's joint k.
  bones = skinned.skeleton.bones;
  if (bones.length !== desc.joints.length) throw new Error(`glb has ${bones.length} bones, description ${desc.joints.length}`);
  restLocal = desc.joints.map((j) => new THREE.Matrix4().fromArray(j.rest_local));
  dofs = desc.dofs.map((d) => ({ ...d, unit: new THREE.Vector3(...d.axis).normalize() }));
  restValues = dofs.map((d) => d.rest);
  const byJoint = new Map();
  dofs.forEach((d, i) => {
    if (!byJoint.has(d.joint_index)) byJoint.set(d.joint_index, []);
    byJoint.get(d.joint_index).push(i);
  });
  jointDofs = [...byJoint.entries()];
  stats.creature = desc.creature;
  stats.dofSet = desc.dof_set;
  $('hud-creature').textContent = desc.creature;
  frameCamera();
  applyCreatureValues(restValues);
  refreshStages();
  setInterval(refreshStages, 3000);  // a stage that starts later (or stops) shows up
  connect();
  requestAnimationFrame(frame);
  if (opt.camera) setCamera(true);
  stats.ready = true;
}

const ready = init().catch((err) => {
  stats.error = String(err && err.message ? err.message : err);
  showMessage(`stage: ${stats.error}`);
  throw err;
});

window.stage = {
  ready,
  applyPose,                 // pose-order values (as in creature.pose frames)
  applyCreatureValues,       // creature DOF order (as in clips)
  playClip,                  // (name, {loop, speed}) -> Promise<finished: boolean>
  stopClip,
  countdown,                 // (seconds, text) -> Promise
  prompt,                    // (text | null)
  setLive,                   // (on): apply live poses or not (the skeleton stays live)
  setHud,
  setCamera,                 // (on): show the camera view (thumbnail + landmarks) or not
  cameraView: () => cameraLast,  // the last camera record drawn (landmarks, sizes; no JPEG)
  switchStage,               // (name): open that stage of the stack (false: unknown or this one)
  refreshStages,             // ask GET /api/stages again now (-> stageStats.stages)
  description: () => desc,
  skeletonInfo,              // the skeleton's scale, anchor and world bounds beside the creature
  serverNow,                 // stage-clock ms, or null before the first pong
  // Joint world matrices (column-major 16 each, joint order of the description) as posed now.
  jointGlobals: () => {
    scene.updateMatrixWorld(true);
    return bones.map((b) => b.matrixWorld.elements.slice());
  },
  cameraInfo: () => ({
    view: camera.matrixWorldInverse.elements.slice(),
    proj: camera.projectionMatrix.elements.slice(),
    width: renderer.domElement.width,
    height: renderer.domElement.height,
  }),
};
