#version 300 es
// One fragment = one ray: the algorithm of the CPU player (vitrina/player/kernel.py), line for line,
// so that the two check each other (docs/asset-format.md, "Rendering rules").
//   clip the unit ray to the scene box; samples at t = tNear + (n + 1/2) * step; level k samples
//   only at n divisible by 2^k; trilinear reads over the bricks (colour renormalised over the
//   corners that exist); LOD by distance with linear blending in bands; empty-space skipping over
//   skip cells and macro cells that snaps back onto the n grid (so it changes no pixel);
//   front-to-back compositing that stops at transmittance < uEarlyStop.
precision highp float;
precision highp int;
precision highp usampler3D;
precision highp isampler3D;

const int MAX_LEVELS = 8;
const int MACRO = 4;  // skip cells per macro cell and axis (the player's MACRO)

// Brick pool of every level, concatenated: one texel per voxel, (packed RGB, density code). Brick b
// sits at atlas brick (b % A.x, (b / A.x) % A.y, b / (A.x * A.y)), voxels x, y, z along texture x, y, z.
uniform usampler3D uPool;
uniform ivec2 uAtlas;  // A: bricks per atlas row (x) and per atlas slice (y)
uniform int uBrickShift;  // log2 of the brick size B (one B for all levels)
// Per-level grids stacked along texture z: indirection (global brick id or -1), skip cells, macro cells.
uniform isampler3D uIndirection;
uniform usampler3D uSkip;
uniform usampler3D uMacro;

uniform vec3 uOrigin[MAX_LEVELS];  // world position of voxel (0, 0, 0)'s corner
uniform float uVoxel[MAX_LEVELS];  // voxel size, scene units
uniform ivec3 uBricks[MAX_LEVELS];
uniform int uIndZ[MAX_LEVELS];  // z offset of the level in uIndirection
uniform int uCell[MAX_LEVELS];  // voxels per skip cell
uniform ivec3 uSkipDims[MAX_LEVELS];
uniform int uSkipZ[MAX_LEVELS];
uniform ivec3 uMacroDims[MAX_LEVELS];
uniform int uMacroZ[MAX_LEVELS];
uniform ivec3 uRgbBits[MAX_LEVELS];
uniform vec3 uRgbMin[MAX_LEVELS];
uniform vec3 uRgbMax[MAX_LEVELS];
// density of each uint8 code per level (eq. 16's gamma curve, decoded at load exactly as the player
// decodes it: one fetch instead of a pow per corner, the largest cost of a sample in SwiftShader)
uniform highp sampler2D uDensity;  // R32F, 256 x levels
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

struct Reading {
  float sigma;
  vec3 rgb;
  bool valid;  // some corner exists (colour is meaningful)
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

// global brick id of level k's brick at brick coordinate b (b inside the level)
int brickAt(int k, ivec3 b) {
  return texelFetch(uIndirection, ivec3(b.x, b.y, b.z + uIndZ[k]), 0).r;
}

uvec2 voxelAt(int brick, ivec3 local) {
  ivec3 atlas = ivec3(brick % uAtlas.x, (brick / uAtlas.x) % uAtlas.y, brick / (uAtlas.x * uAtlas.y));
  return texelFetch(uPool, (atlas << uBrickShift) + local, 0).rg;
}

// Trilinear (density, colour) of level k at world point p: voxels floor(g) and floor(g) + 1 per axis,
// g = (p - origin) / voxel - 1/2. Missing voxels read density 0 and drop out of the colour weights.
// (No all-corners-in-one-brick shortcut as in the player: in SwiftShader's SIMD lanes a branch taken
// by some fragments of a quad costs both paths, and measured twice as slow.)
Reading sampleLevel(int k, vec3 p) {
  vec3 g = (p - uOrigin[k]) / uVoxel[k] - 0.5;
  ivec3 i0 = ivec3(floor(g));
  vec3 f = g - vec3(i0);
  ivec3 size = uBricks[k] << uBrickShift;
  int mask = (1 << uBrickShift) - 1;
  float sigma = 0.0, wsum = 0.0;
  vec3 rgb = vec3(0.0);
  for (int c = 0; c < 8; ++c) {
    ivec3 o = ivec3(c >> 2, (c >> 1) & 1, c & 1);
    ivec3 i = i0 + o;
    if (any(lessThan(i, ivec3(0))) || any(greaterThanEqual(i, size))) continue;
    int brick = brickAt(k, i >> uBrickShift);
    if (brick < 0) continue;
    vec3 wv = mix(1.0 - f, f, vec3(o));
    float w = wv.x * wv.y * wv.z;
    uvec2 v = voxelAt(brick, i & mask);
    sigma += w * decodeDensity(v.g, k);
    rgb += w * decodeRgb(v.r, k);
    wsum += w;
  }
  if (wsum <= 1e-12) return Reading(0.0, vec3(0.0), false);
  return Reading(sigma, rgb / wsum, true);
}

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
    Reading r = sampleLevel(k, p);
    if (w < 1.0) {  // inside a band: blend with the next coarser level (eq. 10)
      Reading r2 = sampleLevel(k + 1, p);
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
