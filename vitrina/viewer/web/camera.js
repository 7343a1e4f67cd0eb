// Cameras as the viewer passes them to the march: {c2w: column-major 4x4 OpenGL camera-to-world in
// scene space, fx, fy, cx, cy: pixels, origin at the top-left corner} — vitrina's pinhole model
// (vitrina/cameras.py), and the same JSON that `vitrina render --camera` reads.

export const sub = (a, b) => a.map((v, i) => v - b[i]);
export const add = (a, b) => a.map((v, i) => v + b[i]);
export const scale = (a, s) => a.map((v) => v * s);
export const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
export const normalize = (a) => scale(a, 1 / Math.hypot(...a));

// column-major 4x4 product a * b
export function multiply(a, b) {
  const out = new Float32Array(16);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
    let s = 0;
    for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
    out[c * 4 + r] = s;
  }
  return out;
}

export function translation(t) {
  return new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, t[0], t[1], t[2], 1]);
}

export function scaling(k) {
  return new Float32Array([k, 0, 0, 0, 0, k, 0, 0, 0, 0, k, 0, 0, 0, 0, 1]);
}

// camera-to-world of a camera at eye looking along forward, +z up (vitrina.cameras.look_at)
export function lookAlong(eye, forward) {
  const back = normalize(scale(forward, -1));
  let right = cross([0, 0, 1], back);
  if (Math.hypot(...right) < 1e-9) right = cross([0, 1, 0], back);
  right = normalize(right);
  const up = cross(back, right);
  return new Float32Array([...right, 0, ...up, 0, ...back, 0, ...eye, 1]);
}

// pinhole intrinsics of an OpenGL projection matrix (column-major) for a width x height viewport
export function intrinsicsFromProjection(p, width, height) {
  return { fx: (p[0] * width) / 2, fy: (p[5] * height) / 2, cx: (width * (1 - p[8])) / 2, cy: (height * (1 + p[9])) / 2 };
}

// nerfstudio-style camera JSON (transform_matrix row-major 4x4, fl_x, fl_y, cx, cy, w, h)
export function cameraFromJson(json) {
  const rows = json.transform_matrix;
  const c2w = new Float32Array(16);
  for (let r = 0; r < 4; r++) for (let c = 0; c < 4; c++) c2w[c * 4 + r] = rows[r][c];
  const fy = json.fl_y ?? json.fl_x;
  return { c2w, fx: json.fl_x, fy, cx: json.cx ?? json.w / 2, cy: json.cy ?? json.h / 2, width: json.w, height: json.h };
}

// ... and back, for a march of size march.width x march.height of a width x height view
export function cameraToJson(camera, width, height, march) {
  const sx = march.width / width, sy = march.height / height;
  const rows = [0, 1, 2, 3].map((r) => [0, 1, 2, 3].map((c) => camera.c2w[c * 4 + r]));
  return { transform_matrix: rows, fl_x: camera.fx * sx, fl_y: camera.fy * sy, cx: camera.cx * sx, cy: camera.cy * sy,
           w: march.width, h: march.height };
}
