// The viewer page: load the asset (with progress), build the renderer, draw on demand on the desktop
// (orbit / fly controls, dynamic resolution while moving, a full-resolution frame once still), or
// per headset frame in VR. Assets with dynamic objects get a time slider and play / pause: the clock
// (seconds) drives every object, each looping at its own loop_hz, as `vitrina render` animates them.
// `window.vitrina` exposes rendering of given cameras (at a given time) for tests and benchmarks.

import { AssetError, parseAsset } from './asset.js';
import { cameraFromJson, cameraToJson } from './camera.js';
import { CameraControls } from './controls.js';
import { Renderer } from './renderer.js';
import { DynamicResolution } from './resolution.js';
import { VRSession, vrSupported } from './xr.js';

const DESKTOP_FRAME_MS = 1000 / 60;
const FOV_X_DEG = 40; // horizontal field of view of vitrina's orbit cameras (vitrina render --orbit)
const STILL_MS = 250; // after this long without a change, draw once at full resolution
const STALL_MS = 30000; // an asset download that brings no byte for this long has broken off
const params = new URLSearchParams(location.search);
const fixedScale = params.has('scale') ? Math.min(Math.max(Number(params.get('scale')), 0.05), 1) : null;

const $ = (id) => document.getElementById(id);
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
    this.resolution = new DynamicResolution(DESKTOP_FRAME_MS, { fixed: fixedScale });
    // start where vitrina's orbit cameras do: the box's bounding sphere fills the narrower view
    this.fitCanvas();
    const { fx, width, height } = orbitIntrinsics(canvas.width, canvas.height);
    const radius = 0.5 * Math.hypot(...asset.box[1].map((v, i) => v - asset.box[0][i]));
    const distance = radius / Math.sin(Math.atan((0.5 * Math.min(width, height)) / fx));
    this.controls = new CameraControls(canvas, asset.box, distance, () => this.invalidate());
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
    this.fitCanvas();
    const still = now - this.lastChange > STILL_MS;
    if (!this.dirty && (this.sharp || !still)) return;
    // moving: hold the frame time with a lower resolution; still: one frame at full resolution
    if (frameMs !== null && !still) this.resolution.update(frameMs);
    const scale = still ? (fixedScale ?? 1) : this.resolution.scale;
    const cam = { c2w: this.controls.cameraToWorld(), ...orbitIntrinsics(canvas.width, canvas.height) };
    const march = this.renderer.marchView(cam, cam.width, cam.height, scale);
    this.renderer.presentView(null, [0, 0, cam.width, cam.height], march);
    this.dirty = false;
    this.sharp = scale === (fixedScale ?? 1); // nothing left to refine once still
    this.drewLast = true;
    const readSamples = this.sharp && now - this.samplesAt > 1000;
    if (readSamples) this.samplesAt = now;
    this.hud(this.resolution.frameMs, scale, march, readSamples);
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
    this.vr = new VRSession(this.gl, this.renderer, this.asset.box, fixedScale,
                            (s) => this.hud(s.frameMs, s.scale, s.march, s.frame % 90 === 0),
                            (dt) => { if (this.playing) this.setTime(this.time + dt); });
    $('enter-vr').textContent = 'Exit VR';
    await this.vr.start();
    this.vr = null;
    $('enter-vr').textContent = 'Enter VR';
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

async function start() {
  const gl = canvas.getContext('webgl2', { antialias: false, depth: false, xrCompatible: true });
  if (!gl) throw new Error('this browser has no WebGL2; use a current Chrome, Edge, Firefox or a headset browser');
  const [buffer, shader] = await Promise.all([
    fetchAsset('asset.vitrina'),
    fetch('march.frag.glsl').then((r) => r.text()),
  ]);
  showStatus('preparing textures');
  const asset = parseAsset(buffer);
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
  throw new Error(message);
});
window.vitrina = { ready: ready.then(() => true) };
ready.then((viewer) => Object.assign(window.vitrina, {
  viewer,
  renderCamera: (json, options) => viewer.renderCamera(json, options),
  timeCamera: (json, frames, options) => viewer.timeCamera(json, frames, options),
  captureVR: () => viewer.captureVR(),
}), () => {});
