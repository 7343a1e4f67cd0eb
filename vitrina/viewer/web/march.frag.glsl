#version 300 es
// One fragment = one ray: the algorithm of the CPU player (vitrina/player/kernel.py), line for line,
// so that the two check each other (docs/asset-format.md, "Rendering rules").
//   clip the unit ray to the scene box; samples at t = tNear + (n + 1/2) * step; level k samples
//   only at n divisible by 2^k; trilinear reads over the bricks (color renormalised over the
//   corners that exist); LOD by distance with linear blending in bands; empty-space skipping over
//   skip cells and macro cells that snaps back onto the n grid (so it changes no pixel);
//   front-to-back compositing that stops at transmittance < uEarlyStop.
//
// Dynamic objects (docs/asset-format.md, "Dynamic objects"), as vitrina/player/dynamic.py draws them:
// for the time shown, the player resamples each object into the static levels — at every static
// voxel centre inside the object's region it reads the canonical levels at o + Δ(o, t) (o: the centre
// in object space) and joins that with the static voxel as one medium — and then marches the merged
// levels like static ones. This file does the same on the GPU, so the values and the sampling points
// are the player's (static voxel centres, then the march's trilinear reads of the merged voxels):
//   PASS_RESAMPLE: one fragment per voxel of the static bricks that a region reaches (the "dynamic
//     slots", listed at load): the merged voxel at the current time, as float bits;
//   PASS_ALLOCATE: one fragment per slot: whether the brick holds any dynamic density. Where the
//     static level has no brick the player adds one only then; its voxels without density hold the
//     color the object reads there (black only where no object's read found a voxel), as a static
//     bake stores the field's color in every voxel of a brick, so they darken no trilinear read;
//   neither: the march, reading merged voxels in slot bricks and static ones elsewhere.
// The renderer compiles this file once per pass, with "#define PASS_..." after the first line, and
// runs the two passes whenever the time changes (Renderer.setTime), not per frame.
precision highp float;
precision highp int;
precision highp usampler3D;
precision highp isampler3D;
precision highp usampler2D;
precision highp isampler2D;

const int MAX_LEVELS = 8;  // static levels
const int MAX_SLOTS = 16;  // level slots: the static levels, then the canonical levels of the dynamic objects
const int MAX_DYNAMIC = 4;  // dynamic objects
const int MACRO = 4;  // skip cells per macro cell and axis (the player's MACRO)
const int ROW = 2048;  // texels per row of the 2D tables (slots, merged voxels, allocation): index i at (i % ROW, i / ROW)

// Brick pool of every level slot, concatenated: one texel per voxel, (packed RGB, density code). Brick b
// sits at atlas brick (b % A.x, (b / A.x) % A.y, b / (A.x * A.y)), voxels x, y, z along texture x, y, z.
uniform usampler3D uPool;
uniform ivec2 uAtlas;  // A: bricks per atlas row (x) and per atlas slice (y)
uniform int uBrickShift;  // log2 of the brick size B (one B for all levels and objects)
// Per-slot indirection grids stacked along texture z: (global brick id or -1, dynamic slot or -1).
uniform isampler3D uIndirection;

uniform vec3 uOrigin[MAX_SLOTS];  // world (canonical levels: object) position of voxel (0, 0, 0)'s corner
uniform float uVoxel[MAX_SLOTS];  // voxel size, scene (object) units
uniform ivec3 uBricks[MAX_SLOTS];
uniform int uIndZ[MAX_SLOTS];  // z offset of the slot in uIndirection
uniform ivec3 uRgbBits[MAX_SLOTS];
uniform vec3 uRgbMin[MAX_SLOTS];
uniform vec3 uRgbMax[MAX_SLOTS];
// density of each uint8 code per slot (eq. 16's gamma curve, decoded at load exactly as the player
// decodes it: one fetch instead of a pow per corner, the largest cost of a sample in SwiftShader)
uniform highp sampler2D uDensity;  // R32F, 256 x slots
// the merged voxels of the dynamic slots (float bits of density, r, g, b), B^3 per slot, x-major
uniform usampler2D uDynamicPool;
uniform int uSlotCount;
uniform usampler2D uAllocated;  // per dynamic slot: 1 where the brick holds dynamic density (PASS_ALLOCATE)
// View-dependent color (docs/asset-format.md, "View-dependent color"; only in assets without dynamic
// objects): per voxel of the pool's atlas the 9 coefficient codes, bytes 0-3 in .x, 4-7 in .y, 8 in .z;
// coefficient 3c + j of level k decodes as uViewMin[3k + c][j] + code / 255 * uViewSpan[3k + c][j]
uniform bool uHasView;
uniform usampler3D uView;
uniform vec3 uViewMin[MAX_LEVELS * 3];
uniform vec3 uViewSpan[MAX_LEVELS * 3];
const float VIEW_EPS = 1e-3;  // the diffuse color is clamped to [eps, 1 - eps] before its logit

struct Reading {
  float sigma;
  vec3 rgb;
  bool valid;  // some corner exists (color is meaningful)
};

vec3 decodeRgb(uint v, int k) {
  ivec3 bits = uRgbBits[k];
  uvec3 maxCode = (uvec3(1) << uvec3(bits)) - 1u;
  uvec3 code = uvec3(v >> uint(bits.y + bits.z), v >> uint(bits.z), v) & maxCode;
  return uRgbMin[k] + vec3(code) / vec3(maxCode) * (uRgbMax[k] - uRgbMin[k]);
}

float decodeDensity(uint q, int k) {
  return texelFetch(uDensity, ivec2(q, k), 0).r;
}

// (global brick id, dynamic slot) of slot k's brick at brick coordinate b (b inside the level)
ivec2 brickAt(int k, ivec3 b) {
  return texelFetch(uIndirection, ivec3(b.x, b.y, b.z + uIndZ[k]), 0).rg;
}

// the texel of voxel `local` of pool brick `brick` (in uPool, and in uView alike)
ivec3 atlasTexel(int brick, ivec3 local) {
  ivec3 atlas = ivec3(brick % uAtlas.x, (brick / uAtlas.x) % uAtlas.y, brick / (uAtlas.x * uAtlas.y));
  return (atlas << uBrickShift) + local;
}

uvec2 voxelAt(int brick, ivec3 local) {
  return texelFetch(uPool, atlasTexel(brick, local), 0).rg;
}

ivec2 tableAt(int i) {
  return ivec2(i % ROW, i / ROW);
}

#if !defined(PASS_ALLOCATE)  // (that pass reads uDynamicPool only: it draws into uAllocated)
// Trilinear (density, color) of slot k at point p (world, or object space for a canonical level):
// voxels floor(g) and floor(g) + 1 per axis, g = (p - origin) / voxel - 1/2. Missing voxels read
// density 0 and drop out of the color weights. In the march a brick some dynamic region reaches
// reads its merged voxels; PASS_RESAMPLE reads stored voxels only (it writes the merged ones: a
// texture may not be read where it is drawn into, so that branch is compiled out there).
// (No all-corners-in-one-brick shortcut as in the player: in SwiftShader's SIMD lanes a branch taken
// by some fragments of a quad costs both paths, and measured twice as slow.)
// With uHasView the color is seen along the unit ray direction `dir`: sigmoid(logit(rgb) + a . dir),
// a (per channel) interpolated with the color's weights.
vec3 viewLogit(int brick, ivec3 local, int k, vec3 dir) {
  uvec3 words = texelFetch(uView, atlasTexel(brick, local), 0).xyz;
  vec3 code[3];
  code[0] = vec3(uvec3(words.x, words.x >> 8, words.x >> 16) & 255u);
  code[1] = vec3(uvec3(words.x >> 24, words.y, words.y >> 8) & 255u);
  code[2] = vec3(uvec3(words.y >> 16, words.y >> 24, words.z) & 255u);
  vec3 logit;
  for (int c = 0; c < 3; ++c) {
    vec3 a = uViewMin[3 * k + c] + code[c] / 255.0 * uViewSpan[3 * k + c];
    logit[c] = dot(a, dir);
  }
  return logit;
}

Reading sampleSlot(int k, vec3 p, vec3 dir) {
  vec3 g = (p - uOrigin[k]) / uVoxel[k] - 0.5;
  ivec3 i0 = ivec3(floor(g));
  vec3 f = g - vec3(i0);
  ivec3 size = uBricks[k] << uBrickShift;
  int mask = (1 << uBrickShift) - 1;
  float sigma = 0.0, wsum = 0.0;
  vec3 rgb = vec3(0.0), view = vec3(0.0);
  for (int c = 0; c < 8; ++c) {
    ivec3 o = ivec3(c >> 2, (c >> 1) & 1, c & 1);
    ivec3 i = i0 + o;
    if (any(lessThan(i, ivec3(0))) || any(greaterThanEqual(i, size))) continue;
    ivec2 brick = brickAt(k, i >> uBrickShift);
    ivec3 local = i & mask;
    float s;
    vec3 color, logit = vec3(0.0);
#if !defined(PASS_RESAMPLE)
    if (brick.y >= 0) {
      // a brick a dynamic region reaches: the merged voxel of this time; without a static brick it
      // exists only if the player would have added one (PASS_ALLOCATE's verdict)
      if (brick.x < 0 && texelFetch(uAllocated, tableAt(brick.y), 0).r == 0u) continue;
      int index = (brick.y << (3 * uBrickShift)) + (((local.x << uBrickShift) + local.y) << uBrickShift) + local.z;
      uvec4 v = texelFetch(uDynamicPool, tableAt(index), 0);
      s = uintBitsToFloat(v.x);
      color = uintBitsToFloat(v.yzw);
    } else
#endif
    {
      if (brick.x < 0) continue;
      uvec2 v = voxelAt(brick.x, local);
      s = decodeDensity(v.g, k);
      color = decodeRgb(v.r, k);
      if (uHasView) logit = viewLogit(brick.x, local, k, dir);
    }
    vec3 wv = mix(1.0 - f, f, vec3(o));
    float w = wv.x * wv.y * wv.z;
    sigma += w * s;
    rgb += w * color;
    view += w * logit;
    wsum += w;
  }
  if (wsum <= 1e-12) return Reading(0.0, vec3(0.0), false);
  rgb /= wsum;
  if (uHasView) {
    vec3 c = clamp(rgb, VIEW_EPS, 1.0 - VIEW_EPS);
    rgb = c / (c + (1.0 - c) * exp(-view / wsum));  // sigmoid(logit(c) + view), without the log
  }
  return Reading(sigma, rgb, true);
}
#endif

#if !defined(PASS_RESAMPLE) && !defined(PASS_ALLOCATE)
// ---- the march ------------------------------------------------------------------------------------

// Per static level skip cells and macro cells, stacked along texture z.
uniform usampler3D uSkip;
uniform usampler3D uMacro;
uniform int uCell[MAX_LEVELS];  // voxels per skip cell
uniform ivec3 uSkipDims[MAX_LEVELS];
uniform int uSkipZ[MAX_LEVELS];
uniform ivec3 uMacroDims[MAX_LEVELS];
uniform int uMacroZ[MAX_LEVELS];
uniform int uBands;  // levels - 1 when LOD is on, else 0
uniform vec2 uBand[MAX_LEVELS - 1];  // (start, end), distance from the eye

uniform vec3 uBoxMin;
uniform vec3 uBoxMax;
uniform vec3 uBackground;
uniform float uStep;  // level-0 step, scene units
uniform float uEarlyStop;
uniform bool uSkipEmpty;
uniform int uMaxIterations;  // a bound on the loop, from the box diagonal (a valid file never reaches it)

uniform mat4 uCameraToWorld;  // OpenGL camera-to-world (x right, y up, looking down -z)
uniform vec4 uIntrinsics;  // fx, fy, cx, cy in pixels of the render target, origin top-left
uniform vec4 uViewport;  // x, y, width, height of the render target, pixels

layout(location = 0) out vec4 outColor;
layout(location = 1) out uint outSamples;

// (level k, weight of level k) at distance t: inside band k the sample blends k (weight w) with k + 1
int levelAt(float t, out float w) {
  int k = 0;
  while (k < uBands && t >= uBand[k].y) ++k;
  w = (k < uBands && t > uBand[k].x) ? (uBand[k].y - t) / (uBand[k].y - uBand[k].x) : 1.0;
  return k;
}

// the first band edge beyond t: a jump must not cross one (the set of levels read changes there)
float nextEdge(float t) {
  for (int k = 0; k < uBands; ++k) {
    if (uBand[k].x > t) return uBand[k].x;
    if (uBand[k].y > t) return uBand[k].y;
  }
  return 1e30;
}

// distance (voxels per unit of d) from voxel coordinate g to the far face of cell c (size voxels) along d
float axisExit(float g, int c, int size, float d) {
  if (d > 0.0) return (float((c + 1) * size) - g) / d;
  if (d < 0.0) return (float(c * size) - g) / d;
  return 1e30;
}

// Whether level k's skip cell around point p is empty, and the t where the ray leaves it (an empty
// macro cell is left whole, else the skip cell, empty or not).
bool cellExit(int k, float t, vec3 p, vec3 dir, out float exitT) {
  int cell = uCell[k];
  vec3 g = (p - uOrigin[k]) / uVoxel[k];
  ivec3 s = clamp(ivec3(floor(g / float(cell))), ivec3(0), uSkipDims[k] - 1);
  ivec3 m = s / MACRO;
  bool empty = true;
  int size = cell * MACRO;
  ivec3 c = m;
  if (texelFetch(uMacro, ivec3(m.x, m.y, m.z + uMacroZ[k]), 0).r != 0u) {
    size = cell;
    c = s;
    empty = texelFetch(uSkip, ivec3(s.x, s.y, s.z + uSkipZ[k]), 0).r == 0u;
  }
  float e = min(min(axisExit(g.x, c.x, size, dir.x), axisExit(g.y, c.y, size, dir.y)),
                axisExit(g.z, c.z, size, dir.z)) * uVoxel[k];
  // a hair short of the boundary: landing inside the same cell again only costs one more look-up
  exitT = t + max(e - 1e-4 * uVoxel[k], 0.0);
  return empty;
}

vec2 slab(float o, float d, float lo, float hi) {
  float inv = abs(d) > 1e-12 ? 1.0 / d : 1e12;
  float t0 = (lo - o) * inv, t1 = (hi - o) * inv;
  return vec2(min(t0, t1), max(t0, t1));
}

void main() {
  // pixel centre in the target, origin top-left like vitrina's cameras (gl_FragCoord is bottom-left)
  vec2 pixel = vec2(gl_FragCoord.x - uViewport.x, uViewport.w - (gl_FragCoord.y - uViewport.y));
  vec3 dirCam = vec3((pixel.x - uIntrinsics.z) / uIntrinsics.x, -(pixel.y - uIntrinsics.w) / uIntrinsics.y, -1.0);
  vec3 dir = normalize(mat3(uCameraToWorld) * dirCam);
  vec3 origin = uCameraToWorld[3].xyz;
  vec2 sx = slab(origin.x, dir.x, uBoxMin.x, uBoxMax.x);
  vec2 sy = slab(origin.y, dir.y, uBoxMin.y, uBoxMax.y);
  vec2 sz = slab(origin.z, dir.z, uBoxMin.z, uBoxMax.z);
  float tNear = max(max(sx.x, sy.x), max(sz.x, 0.0)), tFar = min(min(sx.y, sy.y), sz.y);

  float trans = 1.0;
  vec3 acc = vec3(0.0);
  uint samples = 0u;
  int n = 0;
  float occupiedUntil = -1.0;  // samples before this t lie in a cell already found occupied
  for (int it = 0; it < uMaxIterations && tFar > tNear; ++it) {
    float t = tNear + (float(n) + 0.5) * uStep;
    if (t >= tFar) break;
    float w;
    int k = levelAt(t, w);
    int stride = 1 << k;
    if (n % stride != 0) {
      n += stride - n % stride;
      continue;
    }
    vec3 p = origin + t * dir;
    if (uSkipEmpty && t >= occupiedUntil) {
      float exitT;
      bool empty = cellExit(k, t, p, dir, exitT);
      if (w < 1.0) {  // a band reads two levels: the cell is empty only if it is in both
        float exit2;
        empty = cellExit(k + 1, t, p, dir, exit2) && empty;
        exitT = min(exitT, exit2);
      }
      exitT = min(exitT, nextEdge(t));
      if (empty) {
        n = max(int(ceil((exitT - tNear) / uStep - 0.5)), n + 1);
        continue;
      }
      occupiedUntil = exitT;
    }
    ++samples;
    Reading r = sampleSlot(k, p, dir);
    if (w < 1.0) {  // inside a band: blend with the next coarser level (eq. 10)
      Reading r2 = sampleSlot(k + 1, p, dir);
      r.sigma = w * r.sigma + (1.0 - w) * r2.sigma;
      if (r.valid && r2.valid) r.rgb = mix(r2.rgb, r.rgb, w);
      else if (r2.valid) r.rgb = r2.rgb;
    }
    if (r.sigma > 0.0) {
      float alpha = 1.0 - exp(-r.sigma * uStep * float(stride));
      acc += trans * alpha * r.rgb;
      trans *= 1.0 - alpha;
      if (trans < uEarlyStop) break;
    }
    n += stride;
  }
  outColor = vec4(acc + trans * uBackground, 1.0);
  outSamples = samples;
}
#endif

#if defined(PASS_RESAMPLE)
// ---- resampling the dynamic objects into the static bricks (vitrina/player/dynamic.py, merge_dynamic) ----

uniform highp isampler2D uSlots;  // per dynamic slot: (brick x, y, z, static level)
uniform ivec3 uDims[MAX_LEVELS];  // voxels per axis of each static level (the player merges none beyond them)
uniform int uDynamicCount;
uniform mat4 uWorldToObject[MAX_DYNAMIC];  // inverse of the object's transform
uniform float uScale[MAX_DYNAMIC];  // the transform's scale: density per object unit / scale = per world unit
uniform vec3 uRegionMin[MAX_DYNAMIC];
uniform vec3 uRegionSize[MAX_DYNAMIC];  // region_box max - min
uniform ivec3 uRegionDims[MAX_DYNAMIC];
uniform int uRegionZ[MAX_DYNAMIC];
uniform usampler3D uRegion;  // every object's region cells, stacked: cell (x, y, z) at texel (z, y, x + uRegionZ)
uniform vec3 uDeformMin[MAX_DYNAMIC];  // the displacement grids' box, object units
uniform vec3 uDeformSize[MAX_DYNAMIC];
uniform ivec3 uDeformDims[MAX_DYNAMIC];  // D: vertices per axis
uniform vec3 uDispMin[MAX_DYNAMIC];
uniform vec3 uDispSpan[MAX_DYNAMIC];  // displacement_max - displacement_min
// every object's keyframes, stacked: vertex (x, y, z) of keyframe k at texel (z, y, x + k * DX + the
// object's offset) — the file's uint8[K][DX][DY][DZ][3] uploaded as it is
uniform usampler3D uDisplacement;
uniform ivec2 uKeyZ[MAX_DYNAMIC];  // texel z of vertex x = 0 of the two keyframes around the clip time
uniform float uKeyW[MAX_DYNAMIC];  // the second one's weight
uniform vec3 uGain[MAX_DYNAMIC];  // color multiplier at the clip time (1 without gains)
uniform int uCanonical[MAX_DYNAMIC];  // slot of the object's canonical level 0
uniform int uCanonicalLevels[MAX_DYNAMIC];

layout(location = 0) out uvec4 outVoxel;

// the player's in_region: o inside region_box (half-open) and in a cell marked 1
bool inRegion(int j, vec3 o) {
  vec3 r = (o - uRegionMin[j]) / uRegionSize[j];
  if (any(lessThan(r, vec3(0.0))) || any(greaterThanEqual(r, vec3(1.0)))) return false;
  ivec3 cell = clamp(ivec3(r * vec3(uRegionDims[j])), ivec3(0), uRegionDims[j] - 1);
  return texelFetch(uRegion, ivec3(cell.z, cell.y, cell.x + uRegionZ[j]), 0).r != 0u;
}

// the player's displacement_at: Δ (object units) at o, trilinear over the vertices of the two keyframes
// (clamped to the grid's box), then linear in time
vec3 displacementAt(int j, vec3 o) {
  ivec3 dims = uDeformDims[j];
  vec3 g = clamp((o - uDeformMin[j]) / uDeformSize[j], 0.0, 1.0) * vec3(dims - 1);
  ivec3 base = min(ivec3(floor(g)), dims - 2);
  vec3 f = g - vec3(base);
  vec3 q0 = vec3(0.0), q1 = vec3(0.0);
  for (int c = 0; c < 8; ++c) {
    ivec3 o3 = ivec3(c >> 2, (c >> 1) & 1, c & 1);
    vec3 wv = mix(1.0 - f, f, vec3(o3));
    float w = wv.x * wv.y * wv.z;
    ivec3 v = base + o3;
    q0 += w * vec3(texelFetch(uDisplacement, ivec3(v.z, v.y, v.x + uKeyZ[j].x), 0).rgb);
    q1 += w * vec3(texelFetch(uDisplacement, ivec3(v.z, v.y, v.x + uKeyZ[j].y), 0).rgb);
  }
  // each vertex decodes as min + q / 255 * span; the weights sum to 1, so decoding the sum is the same
  vec3 d0 = uDispMin[j] + q0 / 255.0 * uDispSpan[j], d1 = uDispMin[j] + q1 / 255.0 * uDispSpan[j];
  return (1.0 - uKeyW[j]) * d0 + uKeyW[j] * d1;
}

void main() {
  int index = int(gl_FragCoord.y) * ROW + int(gl_FragCoord.x);
  int slot = index >> (3 * uBrickShift);
  if (slot >= uSlotCount) {
    outVoxel = uvec4(0u);
    return;
  }
  int mask = (1 << uBrickShift) - 1;
  int v = index & ((1 << (3 * uBrickShift)) - 1);
  ivec3 local = ivec3(v >> (2 * uBrickShift), (v >> uBrickShift) & mask, v & mask);  // x-major, as bricks
  ivec4 entry = texelFetch(uSlots, tableAt(slot), 0);
  int k = entry.w;
  ivec3 i = (entry.xyz << uBrickShift) + local;
  // the static voxel (zeros where the level has no brick: the player's added brick)
  float sigma = 0.0;
  vec3 rgb = vec3(0.0);
  int brick = brickAt(k, entry.xyz).x;
  bool stored = brick >= 0;
  if (stored) {
    uvec2 q = voxelAt(brick, local);
    sigma = decodeDensity(q.g, k);
    rgb = decodeRgb(q.r, k);
  }
  if (all(lessThan(i, uDims[k]))) {
    vec3 centre = uOrigin[k] + (vec3(i) + 0.5) * uVoxel[k];
    // one object after the other, as the player merges them (the result is their sum either way)
    for (int j = 0; j < MAX_DYNAMIC; ++j) {
      if (j >= uDynamicCount) break;
      vec3 o = (uWorldToObject[j] * vec4(centre, 1.0)).xyz;
      if (!inRegion(j, o)) continue;
      // static level k reads the object's canonical level min(k, count - 1)
      Reading d = sampleSlot(uCanonical[j] + min(k, uCanonicalLevels[j] - 1), o + displacementAt(j, o), vec3(0.0));
      float sigmaD = d.sigma / uScale[j];  // per world unit
      vec3 rgbD = d.rgb * uGain[j];
      // one medium: densities add, colors weighted by density; where both are 0 the static color,
      // or in an added brick the object's color (where its read found a voxel)
      float total = sigma + sigmaD;
      if (total > 0.0) rgb = (sigma * rgb + sigmaD * rgbD) / total;
      else if (!stored && d.valid) rgb = rgbD;
      sigma = total;
    }
  }
  outVoxel = uvec4(floatBitsToUint(sigma), floatBitsToUint(rgb));
}
#endif

#if defined(PASS_ALLOCATE)
// ---- which slot bricks hold dynamic density (the player adds a brick to an empty one only then) ----

layout(location = 0) out uint outAllocated;

void main() {
  int slot = int(gl_FragCoord.y) * ROW + int(gl_FragCoord.x);
  uint hit = 0u;
  if (slot < uSlotCount) {
    int n = 1 << (3 * uBrickShift);
    for (int v = 0; v < n; ++v) {
      if (uintBitsToFloat(texelFetch(uDynamicPool, tableAt((slot << (3 * uBrickShift)) + v), 0).x) > 0.0) {
        hit = 1u;
        break;
      }
    }
  }
  outAllocated = hit;
}
#endif
