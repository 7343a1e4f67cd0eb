// The page's first view, framed on the product (vitrina/viewer/framing.py computes the same, for
// publish's poster). The product is what the asset's dynamic objects hold (a moving product, alone or
// placed in a scene by vitrina compose), else the static object's content. Its box: per axis, the
// span of its voxels' opacity without the TRIM share at each end (stray floaters), at the object's
// coarsest drawn level, a dynamic object's voxels only where its region grid says the product is, in
// world space. The camera looks at the box's centre from ELEVATION_DEG above the horizon, at the
// distance where the box spans FILL of the view's height; further back if the turntable would take
// it past MAX_FILL of the view's width or height at some azimuth.

import { lookAlong } from './camera.js';

export const ELEVATION_DEG = 20;
export const FILL = 0.65;
export const MAX_FILL = [0.9, 0.85]; // width, height
export const TRIM = 0.01;
const TURNTABLE_STEPS = 16; // azimuths checked against MAX_FILL

// The opacity of one voxel's width for each density code of a level (docs/asset-format.md, eq. 16)
function opacities(lv) {
  const g = lv.gamma, lo = lv.densityMin ** g, hi = lv.densityMax ** g;
  return Float64Array.from({ length: 256 }, (_, q) => 1 - Math.exp(-((lo + (q / 255) * (hi - lo)) ** (1 / g)) * lv.voxelSize));
}

// [[min], [max]] in the level's (object) space of the level's content, or null if it has none;
// inside(p) keeps a voxel whose centre is p (object space)
function levelContent(lv, inside = null) {
  const { dims, brickSize: B, bricks, indirection, density, origin, voxelSize: vs } = lv;
  const alpha = opacities(lv);
  const hist = dims.map((n) => new Float64Array(n));
  const B3 = B ** 3;
  for (let bx = 0; bx < bricks[0]; bx++) for (let by = 0; by < bricks[1]; by++) for (let bz = 0; bz < bricks[2]; bz++) {
    const id = indirection[(bx * bricks[1] + by) * bricks[2] + bz];
    if (id < 0) continue;
    for (let x = 0; x < B; x++) {
      const i = bx * B + x;
      if (i >= dims[0]) break;
      for (let y = 0; y < B; y++) {
        const j = by * B + y;
        if (j >= dims[1]) break;
        for (let z = 0; z < B; z++) {
          const k = bz * B + z;
          if (k >= dims[2]) break;
          const w = alpha[density[id * B3 + (x * B + y) * B + z]];
          if (w === 0) continue;
          if (inside && !inside([origin[0] + (i + 0.5) * vs, origin[1] + (j + 0.5) * vs, origin[2] + (k + 0.5) * vs])) continue;
          hist[0][i] += w; hist[1][j] += w; hist[2][k] += w;
        }
      }
    }
  }
  const total = hist[0].reduce((s, v) => s + v, 0);
  if (!(total > 0)) return null;
  const lo = [], hi = [];
  hist.forEach((h, a) => {
    // the first voxel whose running sum reaches TRIM of the total, and the one that reaches 1 - TRIM
    let sum = 0, first = -1, last = h.length - 1;
    for (let i = 0; i < h.length; i++) {
      sum += h[i];
      if (first < 0 && sum >= TRIM * total) first = i;
      if (sum >= (1 - TRIM) * total) { last = i; break; }
    }
    lo.push(origin[a] + Math.max(first, 0) * vs);
    hi.push(origin[a] + (last + 1) * vs);
  });
  return [lo, hi];
}

// the world box around a box in object space, the transform row major (object -> world)
function transformBox(box, m) {
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (let c = 0; c < 8; c++) {
    const p = [0, 1, 2].map((a) => box[(c >> a) & 1][a]);
    for (let r = 0; r < 3; r++) {
      const v = m[4 * r] * p[0] + m[4 * r + 1] * p[1] + m[4 * r + 2] * p[2] + m[4 * r + 3];
      lo[r] = Math.min(lo[r], v);
      hi[r] = Math.max(hi[r], v);
    }
  }
  return [lo, hi];
}

function union(boxes) {
  return [[0, 1, 2].map((a) => Math.min(...boxes.map((b) => b[0][a]))), [0, 1, 2].map((a) => Math.max(...boxes.map((b) => b[1][a])))];
}

// The product's box in world space (parseAsset's asset: dynamic holds the objects the page draws)
export function productBox(asset) {
  const boxes = [];
  for (const o of asset.dynamic) {
    const { regionBox: rb, regionDims: G, region } = o.deformation;
    const inside = (p) => {
      const c = [0, 1, 2].map((a) => Math.floor(((p[a] - rb[0][a]) / (rb[1][a] - rb[0][a])) * G[a]));
      return c.every((v, a) => v >= 0 && v < G[a]) && region[(c[0] * G[1] + c[1]) * G[2] + c[2]] !== 0;
    };
    const box = levelContent(o.levels[o.levels.length - 1], inside);
    if (box) boxes.push(transformBox(box, o.transform));
  }
  if (boxes.length) return union(boxes);
  return levelContent(asset.levels[asset.levels.length - 1]) ?? asset.box;
}

// [width, height] of the box's eight corners seen from an orbit camera, as fractions of the view
function extent(box, target, azimuth, elevation, distance, f, width, height) {
  const ce = Math.cos(elevation);
  const forward = [-ce * Math.cos(azimuth), -ce * Math.sin(azimuth), -Math.sin(elevation)];
  const eye = target.map((v, a) => v - forward[a] * distance);
  const c2w = lookAlong(eye, forward);
  const xs = [], ys = [];
  for (let c = 0; c < 8; c++) {
    const v = [0, 1, 2].map((a) => box[(c >> a) & 1][a] - eye[a]);
    const depth = v[0] * forward[0] + v[1] * forward[1] + v[2] * forward[2];
    if (!(depth > 0)) return [Infinity, Infinity];
    xs.push((f * (v[0] * c2w[0] + v[1] * c2w[1] + v[2] * c2w[2])) / depth);
    ys.push((f * (v[0] * c2w[4] + v[1] * c2w[5] + v[2] * c2w[6])) / depth);
  }
  return [(Math.max(...xs) - Math.min(...xs)) / width, (Math.max(...ys) - Math.min(...ys)) / height];
}

// the nearest distance in [lo, hi] where fits(distance) holds (fits: false near, true far)
function nearest(fits, lo, hi) {
  if (fits(lo)) return lo;
  for (let i = 0; i < 60; i++) {
    const mid = Math.sqrt(lo * hi);
    if (fits(mid)) hi = mid; else lo = mid;
  }
  return hi;
}

// The first orbit for a width x height view of focal f (pixels): {target, distance, azimuth,
// elevation (radians), radius (the box's bounding sphere)}
export function framedOrbit(box, f, width, height) {
  const target = [0, 1, 2].map((a) => 0.5 * (box[0][a] + box[1][a]));
  const radius = 0.5 * Math.hypot(...[0, 1, 2].map((a) => box[1][a] - box[0][a]));
  const elevation = (ELEVATION_DEG * Math.PI) / 180, azimuth = 0;
  const lo = radius * 1.0001, hi = radius * 1e4;
  const fill = nearest((d) => extent(box, target, azimuth, elevation, d, f, width, height)[1] <= FILL, lo, hi);
  const turntable = nearest((d) => Array.from({ length: TURNTABLE_STEPS }, (_, k) => (2 * Math.PI * k) / TURNTABLE_STEPS)
    .every((a) => { const [w, h] = extent(box, target, a, elevation, d, f, width, height); return w <= MAX_FILL[0] && h <= MAX_FILL[1]; }), lo, hi);
  return { target, distance: Math.max(fill, turntable), azimuth, elevation, radius };
}
