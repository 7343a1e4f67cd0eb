// "Enter VR": a WebXR immersive-vr session, one march per eye from the headset's pose and projection.
// The scene (+z up) is placed in front of the viewer's first pose, scaled to table-top size.

import { cameraToJson, intrinsicsFromProjection, multiply, normalize, scaling, translation } from './camera.js';
import { DynamicResolution } from './resolution.js';

const HEADSET_FRAME_MS = 1000 / 90;

export async function vrSupported() {
  return Boolean(navigator.xr) && (await navigator.xr.isSessionSupported('immersive-vr'));
}

const SHOWN_RADIUS_M = 0.5; // the box's bounding sphere is shown 1 m across, table-top size

// Column-major: maps xr +y (up) onto scene +z, xr (x, -z) onto scene (x, y)
const Y_UP_TO_Z_UP = new Float32Array([1, 0, 0, 0, 0, 0, 1, 0, 0, -1, 0, 0, 0, 0, 0, 1]);

function yaw(theta) {  // rotation about xr +y
  const c = Math.cos(theta), s = Math.sin(theta);
  return new Float32Array([c, 0, -s, 0, 0, 1, 0, 0, s, 0, c, 0, 0, 0, 0, 1]);
}

// scene-from-xr (column-major) placing the box's centre 2 shown radii in front of a viewer at pose
// (xr space, metres), at eye height, scene +z up
function placement(pose, box) {
  const [fx, , fz] = normalize([-pose[8], 0, -pose[10] || -1e-6]); // the head's -z, made horizontal
  const centre = box[0].map((v, i) => 0.5 * (v + box[1][i]));
  const radius = 0.5 * Math.hypot(...box[1].map((v, i) => v - box[0][i]));
  const anchor = [pose[12] + 2 * SHOWN_RADIUS_M * fx, pose[13], pose[14] + 2 * SHOWN_RADIUS_M * fz];
  // yaw(t) turns xr -z onto (-sin t, 0, -cos t) = the forward direction; undo it, then the axes, the size
  const toScene = [translation(centre), scaling(radius / SHOWN_RADIUS_M), Y_UP_TO_Z_UP,
                   yaw(-Math.atan2(-fx, -fz)), translation(anchor.map((v) => -v))];
  return toScene.reduce((m, next) => multiply(m, next));
}

// camera-to-world in the scene of an XR view: its pose carried over, rotation kept orthonormal
function viewToScene(sceneFromXr, viewMatrix, box) {
  const m = multiply(sceneFromXr, viewMatrix);
  const k = SHOWN_RADIUS_M / (0.5 * Math.hypot(...box[1].map((v, i) => v - box[0][i])));
  for (let i = 0; i < 11; i++) if (i % 4 !== 3) m[i] *= k;
  return m;
}

export class VRSession {
  // renderer: the Renderer; box: scene box; fixedScale: a resolution scale, or null for dynamic;
  // onFrame(stats): called each frame with {frameMs, scale, march (the last eye's size), frame (count)};
  // beforeFrame(seconds): called before each frame is drawn with the time since the last (playback)
  constructor(gl, renderer, box, fixedScale, onFrame, beforeFrame = () => {}) {
    Object.assign(this, { gl, renderer, box, onFrame, beforeFrame });
    this.resolution = new DynamicResolution(HEADSET_FRAME_MS, { fixed: fixedScale });
    this.captures = [];
  }

  // resolves once the session runs; this.ended resolves when it ends
  async start() {
    const session = await navigator.xr.requestSession('immersive-vr');
    await this.gl.makeXRCompatible();
    session.updateRenderState({ baseLayer: new XRWebGLLayer(session, this.gl) });
    this.space = await session.requestReferenceSpace('local');
    this.session = session;
    this.ended = new Promise((resolve) => session.addEventListener('end', resolve));
    session.requestAnimationFrame((t, f) => this.frame(t, f));
  }

  // the next frame's eye images as marched: [{eye, rgba (Uint8Array, top row first), samples, camera JSON}]
  capture() {
    return new Promise((resolve) => this.captures.push(resolve));
  }

  frame(time, frame) {
    const session = frame.session;
    session.requestAnimationFrame((t, f) => this.frame(t, f));
    const pose = frame.getViewerPose(this.space);
    if (!pose) return;
    if (!this.sceneFromXr) this.sceneFromXr = placement(pose.transform.matrix, this.box);
    const frameMs = this.lastTime === undefined ? HEADSET_FRAME_MS : time - this.lastTime;
    this.lastTime = time;
    this.beforeFrame(Math.min(Math.max(frameMs, 0), 100) / 1000);
    const scale = this.resolution.scale;
    const layer = session.renderState.baseLayer;
    const waiting = this.captures.splice(0);
    const shots = [];
    let march = null;
    for (const view of pose.views) {
      const vp = layer.getViewport(view);
      if (!vp.width || !vp.height) continue;
      const camera = { c2w: viewToScene(this.sceneFromXr, view.transform.matrix, this.box),
                       ...intrinsicsFromProjection(view.projectionMatrix, vp.width, vp.height) };
      march = this.renderer.marchView(camera, vp.width, vp.height, scale);
      if (waiting.length) {
        shots.push({ eye: view.eye, ...this.renderer.readMarch(march), camera: cameraToJson(camera, vp.width, vp.height, march) });
      }
      this.renderer.presentView(layer.framebuffer, [vp.x, vp.y, vp.width, vp.height], march);
    }
    waiting.forEach((resolve) => resolve(shots));
    this.resolution.update(frameMs);
    this.frames = (this.frames ?? 0) + 1;
    if (march) this.onFrame({ frameMs: this.resolution.frameMs, scale, march, frame: this.frames });
  }

  end() {
    return this.session ? this.session.end() : Promise.resolve();
  }
}
