// The diffhead viewer page: a GLB through three.js's GLTFLoader, driven live by the FLAME
// formula of flame_rig.js (sliders, a FLAME sequence) or by the file's own animation
// (AnimationMixer), with a timeline, view toggles, a studio light, screenshots and file drops.
// window.diffhead is the test API (setParams, vertices, playClip, sliderValues, timeline, ...).

import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { RoomEnvironment } from 'three/addons/environments/RoomEnvironment.js';
import { JOINTS, applyFlame, readFlame, readRig, worldVertices } from './flame_rig.js';

const api = window.diffhead;
const $ = (id) => document.getElementById(id);
const say = (text, error = false) => { $('status').textContent = text; $('status').classList.toggle('error', error); };

// the pose sliders: [label, joint index, axis, min, max] in degrees of FLAME's axis-angle;
// "eyes" drives both eyes (joint 3 shown, 4 follows)
const POSE_CONTROLS = [
  ['jaw open', 2, 0, 0, 40], ['jaw side', 2, 1, -15, 15],
  ['neck nod', 1, 0, -45, 45], ['neck turn', 1, 1, -60, 60], ['neck tilt', 1, 2, -40, 40],
  ['eyes up/down', 3, 0, -30, 30], ['eyes left/right', 3, 1, -35, 35],
  ['head turn', 0, 1, -90, 90],
];
const DEFAULT_SLIDERS = 10;

const state = { expression: [], pose: new Array(15).fill(0), translation: [0, 0, 0] };
let rig, model, scene, camera, renderer, controls, lights, environment, grid, axes;
let mixer = null, clipAction = null, clip = null, sequence = null;
let modelName = 'model', modelUrl = '/model.glb', modelBlobUrl = null;
const sliders = { expression: [], pose: [] }; // {input, show} of each slider on the page
// what the timeline plays: its source ('sequence' | 'clip'), the frame shown, playing since
const timeline = { source: null, frame: 0, playing: null };
// the view is drawn when something changed (an orbit, a slider, a frame, a toggle), not at every
// animation frame: an idle page costs nothing (SwiftShader in the tests, a laptop's battery)
let dirty = true;
const invalidate = () => { dirty = true; };

// -- the scene ------------------------------------------------------------------------------------
function setup() {
  const view = $('view');
  renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio);
  renderer.setSize(view.clientWidth, view.clientHeight);
  renderer.outputColorSpace = THREE.SRGBColorSpace;
  renderer.toneMapping = THREE.NeutralToneMapping;
  view.prepend(renderer.domElement);
  scene = new THREE.Scene();
  scene.background = new THREE.Color(0xd9dce0);
  const key = new THREE.DirectionalLight(0xffffff, 1.2);
  key.position.set(0.5, 0.8, 1.2);
  lights = { studio: [key], flat: [new THREE.HemisphereLight(0xffffff, 0x606070, 2.2), key.clone()] };
  lights.flat[1].intensity = 1.6;
  for (const light of [...lights.studio, ...lights.flat]) scene.add(light);
  camera = new THREE.PerspectiveCamera(30, view.clientWidth / view.clientHeight, 0.01, 20);
  controls = new OrbitControls(camera, renderer.domElement);
  controls.addEventListener('start', () => $('hint').classList.add('faded'));
  controls.addEventListener('change', invalidate);
  window.addEventListener('resize', () => {
    camera.aspect = view.clientWidth / view.clientHeight;
    camera.updateProjectionMatrix();
    renderer.setSize(view.clientWidth, view.clientHeight);
    invalidate();
  });
}

function setLighting(kind) {
  if (kind === 'studio' && !environment) {
    // three.js's own studio room as the environment map, made once on first use (seconds with
    // software WebGL: after the page has loaded, not before)
    const pmrem = new THREE.PMREMGenerator(renderer);
    environment = pmrem.fromScene(new RoomEnvironment(), 0.04).texture;
    pmrem.dispose();
  }
  scene.environment = kind === 'studio' ? environment : null;
  invalidate();
  for (const [name, group] of Object.entries(lights)) for (const light of group) light.visible = name === kind;
  $('lighting').value = kind;
}

function setHelpers() {
  // sized to the head once one is loaded: a 10 cm grid under it, 10 cm axes at FLAME's origin
  const box = model ? new THREE.Box3().setFromObject(model) : null;
  const size = box ? box.getSize(new THREE.Vector3()).length() : 0.3;
  for (const helper of [grid, axes]) if (helper) { scene.remove(helper); helper.dispose(); }
  grid = new THREE.GridHelper(Math.max(1, Math.ceil(size * 4)), Math.max(10, Math.ceil(size * 40)), 0x555555, 0x999999);
  grid.position.y = box ? box.min.y : 0;
  axes = new THREE.AxesHelper(0.1);
  grid.visible = $('grid').checked;
  axes.visible = $('axes').checked;
  scene.add(grid, axes);
  invalidate();
}

function setWireframe(on) {
  $('wireframe').checked = on;
  model?.traverse((o) => {
    if (o.isMesh) for (const m of [].concat(o.material)) m.wireframe = on;
  });
  invalidate();
}

function frameHead(object) {
  const box = new THREE.Box3().setFromObject(object);
  const centre = box.getCenter(new THREE.Vector3());
  const size = box.getSize(new THREE.Vector3()).length();
  const distance = size / (2 * Math.tan((camera.fov * Math.PI) / 360)) * 1.1;
  camera.position.set(centre.x, centre.y, centre.z + distance); // FLAME faces +Z
  camera.near = distance / 100;
  camera.far = distance * 100;
  camera.updateProjectionMatrix();
  controls.target.copy(centre);
  controls.update();
}

function stats() {
  let vertices = 0, triangles = 0, morphTargets = 0;
  for (const mesh of rig.meshes) {
    const g = mesh.geometry;
    vertices += g.attributes.position.count;
    triangles += (g.index ? g.index.count : g.attributes.position.count) / 3;
    morphTargets += Object.keys(mesh.morphTargetDictionary || {}).length;
  }
  return { vertices, triangles, morphTargets, bones: rig.meshes[0].skeleton.bones.length,
           expressionComponents: rig.expressionCount };
}

function showStats() {
  const s = stats();
  const n = (x) => x.toLocaleString('en-US');
  $('stats').textContent = `${n(s.vertices)} vertices · ${n(s.triangles)} triangles · ${n(s.morphTargets)} morph targets `
    + `(${s.expressionComponents} expression) · ${s.bones} bones`;
}

// -- sliders ----------------------------------------------------------------------------------------
function slider(parent, label, title, min, max, step, value, oninput) {
  const row = document.createElement('div');
  row.className = 'row';
  row.title = title;
  const name = document.createElement('label');
  name.textContent = label;
  const input = Object.assign(document.createElement('input'), { type: 'range', min, max, step, value });
  input.setAttribute('aria-label', label);
  const shown = document.createElement('output');
  const show = () => { shown.textContent = Number(input.value).toFixed(step < 1 ? 2 : 0); };
  input.addEventListener('input', () => { show(); pause(); oninput(Number(input.value)); apply(); });
  show();
  row.append(name, input, shown);
  parent.appendChild(row);
  return { input, show };
}

function expressionLabel(e) {
  // the component's name where the head model gives one (the stand-in's "smile"); FLAME's
  // are a PCA basis with no names: its index. The morph target's name in the tooltip
  const base = `${rig.expPrefix}${String(e).padStart(3, '0')}`;
  const morph = rig.suffixes ? `${base}${rig.suffixes[0]} / ${rig.suffixes[1]}` : base;
  const named = rig.expressionNames && rig.expressionNames[e];
  return [named || `expression ${e}`, `FLAME expression component ${e} (morph target ${morph})`];
}

function buildExpressionSliders(count) {
  const box = $('expression');
  box.replaceChildren();
  const E = rig.expressionCount;
  const n = Math.max(0, Math.min(E, Math.floor(Number(count) || 0)));
  $('count').value = n; // a box that said 99 while 24 sliders showed misled
  sliders.expression = [];
  for (let e = 0; e < n; e++) {
    const [label, title] = expressionLabel(e);
    sliders.expression.push(slider(box, label, title, -3, 3, 0.01, state.expression[e] ?? 0,
      (v) => { state.expression[e] = v; }));
  }
  $('count-of').textContent = `of ${E}`;
}

function buildPoseSliders() {
  const box = $('pose');
  box.replaceChildren();
  sliders.pose = POSE_CONTROLS.map(([label, j, axis, min, max]) => {
    const title = `${JOINTS[j]}${j === 3 ? ' and right_eye' : ''}: axis-angle component ${'xyz'[axis]}, degrees`;
    const control = slider(box, label, title, min, max, 1, (state.pose[3 * j + axis] * 180) / Math.PI, (deg) => {
      const rad = (deg * Math.PI) / 180;
      state.pose[3 * j + axis] = rad;
      if (j === 3) state.pose[3 * 4 + axis] = rad; // both eyes together
    });
    return { ...control, j, axis };
  });
}

/** The sliders show `params` (what is on screen) without moving anything. */
function showOnSliders(params) {
  state.expression = Array.from(params.expression);
  state.pose = Array.from(params.pose);
  sliders.expression.forEach((s, e) => { s.input.value = state.expression[e] ?? 0; s.show(); });
  for (const s of sliders.pose) { s.input.value = (state.pose[3 * s.j + s.axis] * 180) / Math.PI; s.show(); }
}

function apply() {
  mixer?.stopAllAction();
  applyFlame(rig, state);
  invalidate();
}

function neutral() {
  pause();
  state.expression = new Array(rig.expressionCount).fill(0);
  state.pose = new Array(15).fill(0);
  state.translation = [0, 0, 0];
  apply();
  buildExpressionSliders($('count').value);
  buildPoseSliders();
}

// -- the timeline: a sequence through the formula, or the file's own clip ---------------------------------
function clipTimes() {
  // the exporter samples every frame: the track with the most keys has one time per frame
  return clip.tracks.reduce((a, b) => (b.times.length > a.times.length ? b : a)).times;
}

function frameCount(source = timeline.source) {
  if (source === 'sequence') return sequence ? sequence.expression.length : 0;
  if (source === 'clip') return clip ? clipTimes().length : 0;
  return 0;
}

function fps(source = timeline.source) {
  if (source === 'sequence') return sequence.fps || 25;
  const times = clipTimes();
  return times.length > 1 ? (times.length - 1) / (times[times.length - 1] - times[0]) : 25;
}

/** Show frame `t` of `source` (and its values on the sliders and the timeline); the clip's time in seconds. */
function showFrame(source, t) {
  const frames = frameCount(source);
  if (!(Number.isInteger(t) && t >= 0 && t < frames)) {
    throw new Error(`frame ${t}: the ${source} has frames 0 to ${frames - 1}`);
  }
  let time = null;
  if (source === 'sequence') {
    const expression = sequence.expression[t].slice(0, rig.expressionCount); // more components than the file: the file's
    mixer?.stopAllAction();
    applyFlame(rig, { expression, pose: sequence.pose[t] });
    showOnSliders({ expression, pose: sequence.pose[t] });
  } else {
    time = clipTimes()[t];
    clipAction.reset().play();
    mixer.setTime(time);
    rig.bones[0].parent?.updateMatrixWorld(true);
    showOnSliders(readFlame(rig)); // the sliders follow the file's animation
  }
  invalidate();
  timeline.source = source;
  timeline.frame = t;
  $('source').value = source;
  $('scrub').max = frames - 1;
  $('scrub').value = t;
  $('frame').textContent = `${t + 1} / ${frames}`;
  return time;
}

function play() {
  if (!timeline.source) return;
  if (timeline.frame >= frameCount() - 1) timeline.frame = 0; // at the end: from the start
  timeline.playing = { start: performance.now(), from: timeline.frame };
  showFrame(timeline.source, timeline.frame); // at once: the frame it plays from, not what the sliders had set
  $('play').textContent = 'Pause';
}

function pause() {
  timeline.playing = null;
  $('play').textContent = 'Play';
}

function setupTimeline() {
  const sources = [];
  if (sequence) sources.push(['sequence', `sequence ${sequence.source} (${sequence.expression.length} frames)`]);
  if (clip) sources.push(['clip', `clip "${clip.name}" (${clipTimes().length} frames)`]);
  $('source').replaceChildren(...sources.map(([value, text]) => Object.assign(document.createElement('option'), { value, textContent: text })));
  $('animation').hidden = !sources.length;
  $('no-animation').hidden = !!sources.length;
  if (!sources.length) { timeline.source = null; return; }
  if (!sources.some(([value]) => value === timeline.source)) timeline.source = sources[0][0];
  $('source').value = timeline.source;
  $('scrub').max = frameCount() - 1;
  $('frame').textContent = `${Math.min(timeline.frame, frameCount() - 1) + 1} / ${frameCount()}`;
}

function tick(now) {
  requestAnimationFrame(tick);
  if (timeline.playing) {
    const seconds = Math.max(0, now - timeline.playing.start) / 1000; // a frame's timestamp may precede the click
    const frames = frameCount();
    const t = (timeline.playing.from + Math.floor(seconds * fps())) % frames;
    if (t !== timeline.frame) showFrame(timeline.source, t);
  }
  if (dirty) {
    dirty = false;
    renderer.render(scene, camera);
  }
}

// -- files: the served model, a dropped or opened .glb or .npz --------------------------------------------
function loading(text, fraction = null) {
  $('loading').hidden = text == null;
  if (text == null) return;
  $('loading-text').textContent = text;
  if (fraction == null) $('loading-bar').removeAttribute('value');
  else $('loading-bar').value = fraction;
}

const megabytes = (bytes) => `${(bytes / 1e6).toFixed(1)} MB`;

function fetchModel(url, name) {
  return new Promise((resolve, reject) => {
    new GLTFLoader().load(url, resolve, (event) => {
      const total = event.lengthComputable ? event.total : 0;
      loading(`loading ${name}: ${megabytes(event.loaded)}${total ? ` of ${megabytes(total)}` : ''}`,
        total ? event.loaded / total : null);
    }, reject);
  });
}

function disposeModel() {
  if (!model) return;
  scene.remove(model);
  model.traverse((o) => {
    if (o.geometry) o.geometry.dispose();
    for (const m of [].concat(o.material || [])) {
      for (const value of Object.values(m)) if (value?.isTexture) value.dispose();
      m.dispose();
    }
  });
  model = null;
}

function useModel(gltf, name, url) {
  const next = readRig(gltf.scene); // refused before the shown model is replaced
  pause();
  disposeModel();
  if (modelBlobUrl && modelBlobUrl !== url) URL.revokeObjectURL(modelBlobUrl);
  modelBlobUrl = url.startsWith('blob:') ? url : null;
  model = gltf.scene;
  rig = next;
  modelName = name;
  modelUrl = url;
  scene.add(model);
  frameHead(model);
  setHelpers();
  setWireframe($('wireframe').checked);
  mixer = clip = clipAction = null;
  if (gltf.animations.length) {
    clip = gltf.animations[0];
    mixer = new THREE.AnimationMixer(model);
    clipAction = mixer.clipAction(clip);
    clipAction.setLoop(THREE.LoopOnce);
    clipAction.clampWhenFinished = true;
  }
  if (!clip && timeline.source === 'clip') timeline.source = null;
  $('title').textContent = name;
  $('count').max = rig.expressionCount;
  $('count').value = Math.min(DEFAULT_SLIDERS, rig.expressionCount);
  showStats();
  setupTimeline();
  neutral();
  describe();
}

function describe() {
  const notes = [`three.js r${THREE.REVISION}`];
  if (!rig.hasRig) notes.push('no diffhead_rig extras (an export by an older diffhead): the joints stay at their neutral place');
  if (clip) notes.push(`animation "${clip.name}": ${clipTimes().length} frames`);
  if (sequence) notes.push(`sequence ${sequence.source}: ${sequence.expression.length} frames at ${sequence.fps || 25} fps`);
  if (sequence && sequence.expression[0]?.length > rig.expressionCount) {
    notes.push(`the sequence has ${sequence.expression[0].length} expression components; the first ${rig.expressionCount} drive this file`);
  }
  say(notes.join('\n'));
}

async function openFile(file) {
  const name = file.name || 'file';
  if (/\.glb$/i.test(name)) {
    loading(`reading ${name} ...`);
    const url = URL.createObjectURL(file);
    try {
      useModel(await fetchModel(url, name), name.replace(/\.glb$/i, ''), url);
    } catch (error) {
      URL.revokeObjectURL(url);
      throw error;
    } finally {
      loading(null);
    }
  } else if (/\.npz$/i.test(name)) {
    // read by the server with the one sequence reader (diffhead_formats.sequence), not a second one here
    const response = await fetch(`/sequence?name=${encodeURIComponent(name)}`, { method: 'POST', headers: { 'Content-Type': 'application/octet-stream' },
                                                body: await file.arrayBuffer() });
    const body = await response.text();
    if (!response.ok) throw new Error(body.replace(/^\d+: /, '').trim());
    sequence = JSON.parse(body);
    timeline.source = 'sequence';
    pause();
    setupTimeline();
    showFrame('sequence', 0);
    describe();
  } else {
    throw new Error(`${name}: open a .glb (a diffhead export) or a .npz (a FLAME sequence)`);
  }
}

async function openFiles(files) {
  for (const file of files) {
    try {
      await openFile(file);
    } catch (error) {
      say(`could not open ${file.name}: ${error.message}`, true);
      throw error;
    }
  }
}

function download(url, filename) {
  const link = Object.assign(document.createElement('a'), { href: url, download: filename });
  document.body.appendChild(link);
  link.click();
  link.remove();
}

function screenshot() {
  renderer.render(scene, camera);
  renderer.domElement.toBlob((blob) => {
    const url = URL.createObjectURL(blob);
    download(url, `${modelName}.png`);
    setTimeout(() => URL.revokeObjectURL(url), 10000);
  }, 'image/png');
}

function wire() {
  $('wireframe').onchange = (event) => setWireframe(event.target.checked);
  $('grid').onchange = (event) => { grid.visible = event.target.checked; invalidate(); };
  $('axes').onchange = (event) => { axes.visible = event.target.checked; invalidate(); };
  $('lighting').onchange = (event) => setLighting(event.target.value);
  $('screenshot').onclick = screenshot;
  $('download').onclick = () => download(modelUrl, `${modelName}.glb`);
  $('open').onclick = () => $('file').click();
  $('file').onchange = (event) => { openFiles([...event.target.files]).catch(() => {}); event.target.value = ''; };
  $('neutral').onclick = neutral;
  $('count').addEventListener('change', () => buildExpressionSliders($('count').value));
  $('play').onclick = () => (timeline.playing ? pause() : play());
  $('scrub').addEventListener('input', () => { pause(); showFrame(timeline.source, Number($('scrub').value)); });
  $('source').onchange = (event) => { pause(); showFrame(event.target.value, 0); };
  window.addEventListener('keydown', (event) => {
    if (event.code === 'Space' && timeline.source && event.target.tagName !== 'INPUT') {
      event.preventDefault();
      timeline.playing ? pause() : play();
    }
  });
  const view = $('view');
  view.addEventListener('dragover', (event) => { event.preventDefault(); view.classList.add('dropping'); });
  view.addEventListener('dragleave', () => view.classList.remove('dropping'));
  view.addEventListener('drop', (event) => {
    event.preventDefault();
    view.classList.remove('dropping');
    api.dropped = openFiles([...event.dataTransfer.files]); // the test API awaits it
    api.dropped.catch(() => {});
  });
}

async function main() {
  setup();
  wire();
  const config = await (await fetch('/config.json')).json();
  if (config.sequence) sequence = await (await fetch('/sequence.json')).json();
  loading(`loading ${config.name}.glb ...`);
  try {
    useModel(await fetchModel('/model.glb', `${config.name}.glb`), config.name, '/model.glb');
  } finally {
    loading(null);
  }
  setLighting($('lighting').value);
  requestAnimationFrame(tick);

  Object.assign(api, {
    three: THREE.REVISION,
    info: () => ({
      expressionCount: rig.expressionCount, hasRig: rig.hasRig, restMismatch: rig.restMismatch, joints: JOINTS,
      clipFrames: clip ? clipTimes().length : 0, sequenceFrames: sequence ? sequence.expression.length : 0,
      meshes: rig.meshes.map((m) => m.geometry.attributes.position.count), name: modelName,
    }),
    stats,
    /** expression (<= E), pose (15 axis-angle, radians), translation (3, metres): the page's formula */
    setParams: (params) => { pause(); mixer?.stopAllAction(); applyFlame(rig, params); invalidate(); },
    vertices: () => worldVertices(rig),
    /** the file's own animation at frame `frame` (AnimationMixer); returns the frame's time in seconds */
    playClip: (frame) => { pause(); if (!clip) throw new Error('the GLB has no animation'); return showFrame('clip', frame); },
    /** frame t of the sequence through the page's formula */
    showSequenceFrame: (t) => { pause(); if (!sequence) throw new Error('no --sequence was given'); showFrame('sequence', t); },
    /** what the sliders show: expression (one per slider) and the 15 pose values (radians) behind them */
    sliderValues: () => ({ expression: sliders.expression.map((s) => Number(s.input.value)),
                           pose: sliders.pose.map((s) => (Number(s.input.value) * Math.PI) / 180) }),
    /** the flame values of what is on screen (the bones and morph weights read back) */
    shownParams: () => readFlame(rig),
    timeline: () => ({ source: timeline.source, frame: timeline.frame, frames: frameCount(), playing: !!timeline.playing }),
    view: () => ({ wireframe: $('wireframe').checked, grid: grid.visible, axes: axes.visible, lighting: $('lighting').value,
                   environment: !!scene.environment }),
    neutral,
    render: () => { renderer.render(scene, camera); },
  });
}

main().then(() => api._resolve(true), (error) => {
  loading(null);
  say(`could not show the model: ${error.message}`, true);
  api._reject(error);
});
