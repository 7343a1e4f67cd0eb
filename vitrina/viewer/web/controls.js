// Desktop camera controls in scene space (+z up, as vitrina's orbit cameras):
//   orbit: drag to turn around the target, wheel to zoom, shift-drag or right-drag to pan;
//   fly:   drag to look, W/A/S/D to move, Q/E down/up, wheel to change speed.
// Both produce an OpenGL camera-to-world matrix (vitrina.cameras.look_at's convention).

import { add, cross, lookAlong, normalize, scale } from './camera.js';

export class CameraControls {
  // view: the first orbit {target, distance (scene units), azimuth, elevation (radians), radius (of the
  // framed box: the fly speed is a radius a second)}, framing.js's framedOrbit
  constructor(element, view, onChange) {
    this.onChange = onChange;
    this.mode = 'orbit';
    this.target = [...view.target];
    this.radius = view.radius;
    this.distance = view.distance;
    this.azimuth = view.azimuth;
    this.elevation = view.elevation;
    this.eye = this.orbitEye();
    this.keys = new Set();
    this.dragging = false;
    this.lastInput = -Infinity; // performance.now() of the user's last drag, wheel or key
    this.speed = this.radius; // fly speed, scene units per second
    this.attach(element);
  }

  orbitEye() {
    const ce = Math.cos(this.elevation);
    return add(this.target, scale([ce * Math.cos(this.azimuth), ce * Math.sin(this.azimuth), Math.sin(this.elevation)], this.distance));
  }

  forward() {
    const ce = Math.cos(this.elevation);
    return [-ce * Math.cos(this.azimuth), -ce * Math.sin(this.azimuth), -Math.sin(this.elevation)];
  }

  cameraToWorld() {
    return lookAlong(this.eye, this.forward());
  }

  setMode(mode) {
    if (mode === 'orbit') {  // orbit around the point in front of the fly camera
      this.target = add(this.eye, scale(this.forward(), this.distance));
    }
    this.mode = mode;
    this.onChange();
  }

  attach(el) {
    let last = null;
    el.addEventListener('contextmenu', (e) => e.preventDefault());
    el.addEventListener('pointerdown', (e) => {
      last = [e.clientX, e.clientY, e.button === 2 || e.shiftKey];
      this.dragging = true;
      this.lastInput = performance.now();
      el.setPointerCapture(e.pointerId);
    });
    el.addEventListener('pointerup', () => { last = null; this.dragging = false; this.lastInput = performance.now(); });
    el.addEventListener('pointermove', (e) => {
      if (!last) return;
      const [dx, dy] = [e.clientX - last[0], e.clientY - last[1]];
      const pan = last[2];
      last = [e.clientX, e.clientY, pan];
      if (pan && this.mode === 'orbit') {
        const c2w = this.cameraToWorld();
        const k = (this.distance * 2) / el.clientHeight;
        this.target = add(this.target, add(scale([c2w[0], c2w[1], c2w[2]], -dx * k), scale([c2w[4], c2w[5], c2w[6]], dy * k)));
      } else {
        const sign = this.mode === 'orbit' ? 1 : -1; // orbit turns the scene, fly turns the head
        this.azimuth -= sign * dx * 0.008;
        this.elevation = Math.max(-1.55, Math.min(1.55, this.elevation + sign * dy * 0.008));
      }
      this.update();
    });
    el.addEventListener('wheel', (e) => {
      e.preventDefault();
      this.lastInput = performance.now();
      if (this.mode === 'orbit') this.distance *= Math.exp(e.deltaY * 0.001);
      else this.speed *= Math.exp(-e.deltaY * 0.001);
      this.update();
    }, { passive: false });
    window.addEventListener('keydown', (e) => {
      if (this.mode !== 'fly') return;
      this.keys.add(e.key.toLowerCase());
      this.lastInput = performance.now();
    });
    window.addEventListener('keyup', (e) => this.keys.delete(e.key.toLowerCase()));
  }

  // fly movement for dt seconds of held keys; true when the camera moved
  step(dt) {
    if (this.mode !== 'fly' || this.keys.size === 0) return false;
    const f = this.forward(), right = normalize(cross(f, [0, 0, 1]));
    const move = { w: f, s: scale(f, -1), d: right, a: scale(right, -1), e: [0, 0, 1], q: [0, 0, -1] };
    let moved = false;
    for (const key of this.keys) {
      if (move[key]) { this.eye = add(this.eye, scale(move[key], this.speed * dt)); moved = true; }
    }
    if (moved) this.onChange();
    return moved;
  }

  // turn the orbit about +z by `radians` without telling onChange (autorotation is not the user's move)
  spin(radians) {
    this.azimuth += radians;
    this.eye = this.orbitEye();
  }

  update() {
    if (this.mode === 'orbit') this.eye = this.orbitEye();
    this.onChange();
  }
}
