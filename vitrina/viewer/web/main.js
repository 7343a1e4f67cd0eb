// The viewer page: load the asset (with progress), build the renderer, draw on demand on the desktop
// (orbit / fly controls, dynamic resolution while moving, a full-resolution frame once still), or
// per headset frame in VR. The first view is framed on the product (framing.js) and turns slowly
// about it until the user touches anything. Assets with dynamic objects play from the start, with a
// time slider and play / pause: the clock (seconds) drives every object, each looping at its own
// loop_hz, as `vitrina render` animates them.
// `window.vitrina` exposes rendering of given cameras (at a given time) for tests and benchmarks.
// The same page serves `vitrina view` and `vitrina publish`: options come from the page's config block
// and the URL (pageOptions), and DOM events tell an embedding page what happens (emit).

import { AssetError, parseAsset } from './asset.js';
import { cameraFromJson, cameraToJson } from './camera.js';
import { CameraControls } from './controls.js';
import { framedOrbit, productBox } from './framing.js';
import { Renderer } from './renderer.js';
import { DynamicResolution } from './resolution.js';
import { VRSession, vrSupported } from './xr.js';

const DESKTOP_FRAME_MS = 1000 / 60;
const FOV_X_DEG = 40; // horizontal field of view of vitrina's orbit cameras (vitrina render --orbit)
const FIRST_SCALE = 0.5; // the resolution scale of the first frames, before any frame time is known
const STILL_MS = 250; // after this long without a change, draw once at full resolution
const STALL_MS = 30000; // an asset download that brings no byte for this long has broken off
const AUTOROTATE_RAD_S = (2 * Math.PI) / 40; // a slow turntable: a turn in 40 s
const CAMERA_EVENT_MS = 250; // vitrina-camera-change fires at most this often (and once when moves stop)

const $ = (id) => document.getElementById(id);

// #rgb, #rrggbb (the # optional) or r,g,b in [0, 1] -> [r, g, b] in [0, 1]; null if it is none of these
export function parseColor(text) {
  const t = String(text).trim().replace(/^#/, '');
  if (/^[0-9a-f]{3}$|^[0-9a-f]{6}$/i.test(t)) {
    const hex = t.length === 3 ? [...t].map((c) => c + c).join('') : t;
    return [0, 2, 4].map((i) => parseInt(hex.slice(i, i + 2), 16) / 255);
  }
  const v = t.split(',').map(Number);
  return v.length === 3 && v.every((x) => Number.isFinite(x) && x >= 0 && x <= 1) ? v : null;
}

const DEFAULT_OPTIONS = {
  autorotate: true, // turn the orbit slowly until the user touches the page (pointer, wheel, key, VR)
  ui: true, // the HUD and the toolbar
  hud: true, // the HUD alone (publish turns it off)
  play: true, // dynamic objects play from the start, looping
  scale: null, // a fixed resolution scale in [0.05, 1], or null for dynamic resolution
  background: null, // [r, g, b] instead of the asset's background
  poster: false, // show the poster until a click, and only then download the asset
  posterImage: null, // the poster's URL (publish writes poster.png), shown while the asset loads
};

// The defaults, then the page's config block (index.html's #vitrina-config), then the URL's query
// (?autorotate=0&ui=0&scale=0.5&background=ffffff&play=0&hud=0&poster=1), each over the one before.
function pageOptions() {
  let config = {};
  try {
    config = JSON.parse($('vitrina-config')?.textContent || '{}');
  } catch (error) {
    console.warn(`vitrina-config is not JSON (${error.message}); using the defaults`);
  }
  const options = { ...DEFAULT_OPTIONS, ...config };
  const params = new URLSearchParams(location.search);
  for (const key of ['autorotate', 'ui', 'hud', 'play', 'poster']) {
    if (params.has(key)) options[key] = !['0', 'false', 'no', 'off'].includes(params.get(key).toLowerCase());
  }
  if (params.has('scale')) options.scale = Number(params.get('scale'));
  if (params.has('background')) options.background = params.get('background');
  const scale = Number(options.scale);
  options.scale = options.scale !== null && Number.isFinite(scale) && scale > 0 ? Math.min(Math.max(scale, 0.05), 1) : null;
  if (options.background !== null) {
    const color = Array.isArray(options.background) ? parseColor(options.background.join(','))
      : parseColor(options.background);
    if (color === null) console.warn(`background ${options.background}: give #rrggbb or r,g,b in [0, 1]; using the asset's`);
    options.background = color;
  }
  return options;
}

const options = pageOptions();
const fixedScale = options.scale;

// A DOM event on window for scripts on this page, and the same as a message to the embedding page
// when inside an <iframe> (events do not cross frames): {source: 'vitrina', type, detail}.
function emit(type, detail = {}) {
  window.dispatchEvent(new CustomEvent(type, { detail }));
  if (window.parent !== window) window.parent.postMessage({ source: 'vitrina', type, detail }, '*');
}
const canvas = $('view');

function showStatus(text, error = false) {
  $('status').hidden = text === null;
  $('status-text').textContent = text ?? '';
  $('status').classList.toggle('error', error);
}

// The asset's bytes, or an AssetError saying the download broke off (fewer bytes than Content-Length,
// a dropped connection, or no byte for STALL_MS): parseAsset then checks the header's length and CRCs.
async function fetchAsset(url) {
  const abort = new AbortController();
  let stalled = false, watchdog = null;
  const alive = () => { clearTimeout(watchdog); watchdog = setTimeout(() => { stalled = true; abort.abort(); }, STALL_MS); };
  const chunks = [];
  let loaded = 0, total = 0;
  const broken = (why) => new AssetError(`the download of the asset broke off after ${loaded} of ` +
    `${total || 'an unknown number of'} bytes (${why}): reload the page; if it recurs, restart vitrina view`);
  try {
    alive();
    const response = await fetch(url, { signal: abort.signal });
    if (!response.ok) throw new AssetError(`the server has no asset (HTTP ${response.status}); restart vitrina view`);
    total = Number(response.headers.get('Content-Length')) || 0;
    const reader = response.body.getReader();
    for (;;) {
      alive();
      const { done, value } = await reader.read();
      if (done) break;
      chunks.push(value);
      loaded += value.length;
      $('progress').value = total ? loaded / total : 0;
      emit('vitrina-progress', { loaded, total });
      showStatus(`loading asset: ${(loaded / 2 ** 20).toFixed(1)}${total ? ` of ${(total / 2 ** 20).toFixed(1)}` : ''} MiB`);
    }
  } catch (error) {
    if (error instanceof AssetError) throw error;
    throw broken(stalled ? `no data for ${STALL_MS / 1000} s` : error.message);
  } finally {
    clearTimeout(watchdog);
  }
  if (total && loaded !== total) throw broken('the connection closed early');
  const bytes = new Uint8Array(loaded);
  let offset = 0;
  for (const c of chunks) { bytes.set(c, offset); offset += c.length; }
  return bytes.buffer;
}

// the pinhole of vitrina's orbit cameras (vitrina render --orbit) for a width x height view
function orbitIntrinsics(width, height) {
  const f = (0.5 * width) / Math.tan((0.5 * FOV_X_DEG * Math.PI) / 180);
  return { fx: f, fy: f, cx: width / 2, cy: height / 2, width, height };
}

function base64(bytes) {
  let text = '';
  for (let i = 0; i < bytes.length; i += 0x8000) text += String.fromCharCode(...bytes.subarray(i, i + 0x8000));
  return btoa(text);
}

function shotToJson(shot) {
  const mean = shot.samples.reduce((s, v) => s + v, 0) / shot.samples.length;
  return { rgba: base64(shot.rgba), width: shot.camera.w, height: shot.camera.h, samplesPerRay: mean, camera: shot.camera, eye: shot.eye };
}

class Viewer {
  constructor(gl, asset, renderer) {
    Object.assign(this, { gl, asset, renderer });
    // the first view fills the screen with the product: its first frames march a quarter of the pixels,
    // and the scale grows from there as fast as frames stay on time
    this.resolution = new DynamicResolution(DESKTOP_FRAME_MS, { fixed: fixedScale, start: FIRST_SCALE });
    // start framed on the product (framing.js), as publish's poster does
    this.fitCanvas();
    const { fx, width, height } = orbitIntrinsics(canvas.width, canvas.height);
    this.productBox = productBox(asset);
    this.controls = new CameraControls(canvas, framedOrbit(this.productBox, fx, width, height),
                                       () => { this.invalidate(); this.cameraMoved(); });
    // the turntable runs until the user touches anything; it does not come back
    this.autorotate = options.autorotate;
    const touched = () => { this.autorotate = false; };
    for (const type of ['pointerdown', 'wheel', 'keydown', 'touchstart']) {
      window.addEventListener(type, touched, { capture: true, passive: true });
    }
    this.cameraEventAt = -Infinity;
    this.cameraEventTimer = null;
    this.firstFrame = true;
    // the slider spans the longest loop; the clock itself runs on (each object wraps on its own)
    this.period = Math.max(0, ...asset.dynamic.map((o) => 1 / o.loopHz));
    this.time = 0; // seconds on the dynamic objects' clock
    this.playing = false;
    this.dirty = true;
    this.sharp = false; // the last frame was drawn at full resolution
    this.samplesAt = -Infinity; // when the HUD last read samples per ray back (a blocking read)
    this.vr = null;
    this.lastFrame = performance.now();
    this.drewLast = false;
    this.lastChange = performance.now();
    window.addEventListener('resize', () => this.invalidate());
    requestAnimationFrame((t) => this.tick(t));
  }

  invalidate() {
    this.dirty = true;
    this.sharp = false;
    this.lastChange = performance.now();
  }

  // vitrina-camera-change after the user's moves: at most every CAMERA_EVENT_MS, and once more when they stop
  cameraMoved() {
    clearTimeout(this.cameraEventTimer);
    const now = performance.now();
    if (now - this.cameraEventAt >= CAMERA_EVENT_MS) {
      this.cameraEventAt = now;
      emit('vitrina-camera-change', this.cameraState());
    } else {
      this.cameraEventTimer = setTimeout(() => this.cameraMoved(), CAMERA_EVENT_MS);
    }
  }

  // {mode, eye, target (orbit), azimuthDeg, elevationDeg, distance}: scene units, +z up
  cameraState() {
    const c = this.controls;
    const deg = (r) => (r * 180) / Math.PI;
    return { mode: c.mode, eye: [...c.eye], target: [...c.target], azimuthDeg: deg(c.azimuth),
             elevationDeg: deg(c.elevation), distance: c.distance };
  }

  fitCanvas() {
    const size = [Math.round(canvas.clientWidth * devicePixelRatio), Math.round(canvas.clientHeight * devicePixelRatio)];
    if (canvas.width !== size[0] || canvas.height !== size[1]) [canvas.width, canvas.height] = size;
  }

  tick(now) {
    requestAnimationFrame((t) => this.tick(t));
    // the time since the previous frame counts as a frame time only when that frame was drawn too
    const frameMs = this.drewLast ? now - this.lastFrame : null;
    const dt = Math.min(Math.max(now - this.lastFrame, 0) / 1000, 0.1);
    this.lastFrame = now;
    this.drewLast = false;
    if (this.vr) return; // the headset drives frames while in VR
    this.controls.step(dt);
    if (this.playing) this.setTime(this.time + dt);
    const c = this.controls;
    if (this.autorotate && c.mode === 'orbit') {
      c.spin(AUTOROTATE_RAD_S * dt);
      this.invalidate();
    }
    this.fitCanvas();
    const still = now - this.lastChange > STILL_MS;
    if (!this.dirty && (this.sharp || !still)) return;
    // moving: hold the frame time with a lower resolution; still: one frame at full resolution
    if (frameMs !== null && !still) this.resolution.update(frameMs);
    const scale = still ? (fixedScale ?? 1) : this.resolution.scale;
    const cam = { c2w: this.controls.cameraToWorld(), ...orbitIntrinsics(canvas.width, canvas.height) };
    const march = this.renderer.marchView(cam, cam.width, cam.height, scale);
    this.renderer.presentView(null, [0, 0, cam.width, cam.height], march);
    if (this.firstFrame) this.shown(march);
    this.dirty = false;
    this.sharp = scale === (fixedScale ?? 1); // nothing left to refine once still
    this.drewLast = true;
    const readSamples = this.sharp && now - this.samplesAt > 1000;
    if (readSamples) this.samplesAt = now;
    this.hud(this.resolution.frameMs, scale, march, readSamples);
  }

  // The first frame is on screen: hide the poster and fire vitrina-load with the page's time to it
  // (ms since navigation started; the GPU is waited for, so the figure is the frame's, not its queueing)
  shown(march) {
    this.firstFrame = false;
    this.renderer.finish();
    $('poster').hidden = true;
    emit('vitrina-load', { firstFrameMs: performance.now(), bytes: this.asset.bytes, width: march.width,
                           height: march.height, levels: this.asset.levels.length,
                           dynamic: this.asset.dynamic.map((o) => o.name) });
  }

  // samples per ray need a blocking read of the march: only when readSamples (about once a second)
  hud(frameMs, scale, march, readSamples) {
    if (readSamples) this.samples = this.renderer.samplesPerRay(march);
    $('hud-frame').textContent = frameMs ? `${frameMs.toFixed(1)} ms` : '-';
    $('hud-scale').textContent = `${Math.round(scale * 100)}% (${march.width}x${march.height})`;
    $('hud-samples').textContent = this.samples === undefined ? '-' : this.samples.toFixed(1);
  }

  // Show the dynamic objects at second t of playback (the renderer merges them for that time; the
  // next frame, or renderCamera, draws it). Without dynamic objects there is nothing to move.
  setTime(t) {
    if (!this.asset.dynamic.length) return;
    this.time = t;
    const states = this.renderer.setTime(t);
    $('time').value = t % this.period;
    $('hud-time').textContent = `${t.toFixed(2)} s (${states.map((s) => `${Math.round(s.u * 100)}%`).join(', ')} of the clip)`;
    this.invalidate();
  }

  togglePlay() {
    this.playing = !this.playing;
    $('play').textContent = this.playing ? 'Pause' : 'Play';
  }

  async enterVR() {
    this.autorotate = false;
    this.vr = new VRSession(this.gl, this.renderer, this.asset.box, fixedScale,
                            (s) => this.hud(s.frameMs, s.scale, s.march, s.frame % 90 === 0),
                            (dt) => { if (this.playing) this.setTime(this.time + dt); });
    $('enter-vr').textContent = 'Exit VR';
    await this.vr.start();
    emit('vitrina-enter-vr', { mode: 'immersive-vr' });
    await this.vr.ended;
    this.vr = null;
    $('enter-vr').textContent = 'Enter VR';
    emit('vitrina-exit-vr', {});
    this.invalidate();
  }

  // Render a nerfstudio-style camera (what `vitrina render --camera` takes) at its own size, full
  // resolution, and read it back: {rgba (base64, top row first), width, height, samplesPerRay, camera}.
  // options: the player's RenderConfig (skip, earlyStop, lod, stepRatio), and time (seconds: setTime first).
  renderCamera(json, options = {}) {
    if (options.time !== undefined) this.setTime(options.time);
    const cam = cameraFromJson(json);
    const march = this.renderer.marchView(cam, cam.width, cam.height, 1, options);
    return shotToJson({ ...this.renderer.readMarch(march), camera: cameraToJson(cam, cam.width, cam.height, march) });
  }

  // Median milliseconds per march of a camera over `frames` frames (each waited for).
  timeCamera(json, frames = 5, options = {}) {
    const cam = cameraFromJson(json);
    const times = [];
    for (let i = 0; i < frames; i++) {
      const start = performance.now();
      this.renderer.marchView(cam, cam.width, cam.height, 1, options);
      this.renderer.finish();
      times.push(performance.now() - start);
    }
    times.sort((a, b) => a - b);
    return times[Math.floor(times.length / 2)];
  }

  // The next VR frame's eye images, as renderCamera returns them.
  async captureVR() {
    if (!this.vr) throw new Error('not in VR');
    return (await this.vr.capture()).map(shotToJson);
  }
}

// With the poster option: the poster and a button; resolves on the click (the asset is not fetched before)
function revealed() {
  showStatus('');
  $('progress').hidden = true;
  $('reveal').hidden = false;
  return new Promise((resolve) => $('reveal').addEventListener('click', () => {
    $('reveal').hidden = true;
    $('progress').hidden = false;
    resolve();
  }, { once: true }));
}

async function start() {
  document.body.classList.toggle('no-ui', !options.ui);
  document.body.classList.toggle('no-hud', !options.hud);
  if (options.posterImage) {
    $('poster').src = options.posterImage;
    $('poster').hidden = false;
    $('status').classList.add('over-poster');
  }
  if (options.poster && options.posterImage) await revealed();
  const gl = canvas.getContext('webgl2', { antialias: false, depth: false, xrCompatible: true });
  if (!gl) throw new Error('this browser has no WebGL2; use a current Chrome, Edge, Firefox or a headset browser');
  const [buffer, shader] = await Promise.all([
    fetchAsset('asset.vitrina'),
    fetch('march.frag.glsl').then((r) => r.text()),
  ]);
  showStatus('preparing textures');
  const asset = parseAsset(buffer);
  asset.bytes = buffer.byteLength;
  if (options.background) asset.background = options.background;
  const renderer = new Renderer(gl, asset, shader);
  const viewer = new Viewer(gl, asset, renderer);
  $('hud-levels').textContent = `${asset.levels.length} (${renderer.stats.bricks} bricks, ${(renderer.stats.textureBytes / 2 ** 20).toFixed(0)} MiB)`;
  $('hud-skipped').textContent = asset.skipped.length ? `not drawn: ${asset.skipped.join(', ')}` : '';
  $('mode').addEventListener('change', (e) => viewer.controls.setMode(e.target.value));
  if (asset.dynamic.length) {
    const slider = $('time');
    slider.max = viewer.period;
    slider.step = viewer.period / 500;
    $('hud-dynamic').textContent = asset.dynamic.map((o) =>
      `${o.name} (${o.deformation.keyframes} keyframes, loops every ${(1 / o.loopHz).toFixed(2)} s)`).join(', ');
    $('hud-time-row').hidden = false;
    for (const el of [slider, $('play')]) {
      el.disabled = false;
      el.title = el === slider ? `playback time, 0 to ${viewer.period.toFixed(2)} s` : 'play / pause the dynamic objects';
    }
    slider.addEventListener('input', (e) => viewer.setTime(Number(e.target.value)));
    $('play').addEventListener('click', () => viewer.togglePlay());
    viewer.setTime(0);
    if (options.play) viewer.togglePlay();
  }
  const vrButton = $('enter-vr');
  if (await vrSupported()) {
    vrButton.disabled = false;
    vrButton.addEventListener('click', () => (viewer.vr ? viewer.vr.end() : viewer.enterVR()));
  } else {
    vrButton.title = window.isSecureContext ? 'no WebXR headset here (open this page in the headset browser)'
      : 'WebXR needs a secure context: open the page as http://localhost (adb reverse tcp:PORT tcp:PORT) or over https';
  }
  showStatus(null);
  return viewer;
}

const ready = start().catch((error) => {
  const message = error instanceof AssetError ? `Cannot show this asset: ${error.message}` : `Viewer error: ${error.message}`;
  showStatus(message, true);
  emit('vitrina-error', { message });
  throw new Error(message);
});
window.vitrina = { ready: ready.then(() => true), options };
ready.then((viewer) => Object.assign(window.vitrina, {
  viewer,
  renderCamera: (json, options) => viewer.renderCamera(json, options),
  timeCamera: (json, frames, options) => viewer.timeCamera(json, frames, options),
  captureVR: () => viewer.captureVR(),
}), () => {});
