// The WebGL2 side of the viewer: the asset's levels as textures (raw quantized codes, decoded in the
// shader as the player decodes them), the skip hierarchy derived at load as the player derives it
// (vitrina/player/scene.py: skip_cell, skip_grid, macro_grid), and one march pass per view into an
// offscreen target at the resolution scale, then an upscale into the view's viewport.
//
// Dynamic objects (vitrina/player/dynamic.py): at load, the static bricks whose voxel centres some
// object's region reaches become "dynamic slots" (listed, float64, with the player's region test), and
// the skip grids count those voxels as occupied (whatever the time, so skipping stays exact); the
// canonical levels join the brick pool. setTime(seconds) maps the time to each object's keyframes and
// gain as the player does and runs the shader's two passes (march.frag.glsl: PASS_RESAMPLE,
// PASS_ALLOCATE) that merge the objects into the slot bricks; every march after that draws that time.

import { MAX_DYNAMIC, MAX_LEVELS, MAX_SLOTS } from './asset.js';

const MACRO = 4; // skip cells per macro cell and axis, as the player's MACRO
const ROW = 2048; // texels per row of the 2D tables (the shader's ROW)
// texture unit of every sampler, the same in each of the shader's passes
const UNITS = { uPool: 0, uIndirection: 1, uSkip: 2, uMacro: 3, uDensity: 4, uDynamicPool: 5, uAllocated: 6,
                uSlots: 7, uDisplacement: 8, uRegion: 9, uView: 10 };

const FULLSCREEN_VS = `#version 300 es
void main() {  // one triangle covering the viewport
  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
  gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}`;

const PRESENT_FS = `#version 300 es
precision highp float;
uniform sampler2D uImage;
uniform vec4 uViewport;  // target viewport, pixels
uniform vec2 uExtent;  // the part of uImage holding the march output, texture coordinates
out vec4 outColor;
void main() {
  outColor = texture(uImage, (gl_FragCoord.xy - uViewport.xy) / uViewport.zw * uExtent);
}`;

// the shader source with `#define pass` after its #version line (null: the march)
function withPass(source, pass) {
  const eol = source.indexOf('\n') + 1;
  return pass ? `${source.slice(0, eol)}#define ${pass}\n${source.slice(eol)}` : source;
}

function compile(gl, vs, fs) {
  const program = gl.createProgram();
  for (const [type, source] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
    const shader = gl.createShader(type);
    gl.shaderSource(shader, source);
    gl.compileShader(shader);
    if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) throw new Error(`shader: ${gl.getShaderInfoLog(shader)}`);
    gl.attachShader(program, shader);
  }
  gl.linkProgram(program);
  if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(`program: ${gl.getProgramInfoLog(program)}`);
  const uniforms = {};
  for (let i = 0; i < gl.getProgramParameter(program, gl.ACTIVE_UNIFORMS); i++) {
    const name = gl.getActiveUniform(program, i).name.replace(/\[0\]$/, '');
    uniforms[name] = gl.getUniformLocation(program, name);
  }
  return { program, uniforms };
}

// a texture read with texelFetch only; size [w, h] (2D) or [w, h, d] (3D), x fastest in data;
// data null: storage only (a render target, or filled by parts)
function texture(gl, internal, format, type, size, data) {
  const target = size.length === 3 ? gl.TEXTURE_3D : gl.TEXTURE_2D;
  const tex = gl.createTexture();
  gl.bindTexture(target, tex);
  gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  if (size.length === 3) {
    gl.texStorage3D(target, 1, internal, ...size);
    if (data) gl.texSubImage3D(target, 0, 0, 0, 0, ...size, format, type, data);
  } else {
    gl.texStorage2D(target, 1, internal, ...size);
    if (data) gl.texSubImage2D(target, 0, 0, 0, ...size, format, type, data);
  }
  return { target, tex };
}

// a 2D render target texture and its framebuffer
function renderTarget(gl, internal, size) {
  const t = texture(gl, internal, null, null, size, null);
  const framebuffer = gl.createFramebuffer();
  gl.bindFramebuffer(gl.FRAMEBUFFER, framebuffer);
  gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, t.tex, 0);
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  return { ...t, framebuffer, size };
}

// Density a code decodes to (eq. 16), as vitrina.quantize.dequantize_density (float64, then float32)
function densityOf(level, q) {
  const lo = level.densityMin ** level.gamma, hi = level.densityMax ** level.gamma;
  return Math.max(lo + (q / 255) * (hi - lo), 0) ** (1 / level.gamma);
}

// Mark the skip cells a sample in which can read voxel (X, Y, Z): trilinear reads reach one voxel
// beyond the cell, so voxel X marks every cell c with c * cell - 1 <= X <= (c + 1) * cell (per axis).
function markVoxel({ dims, grid }, cell, X, Y, Z) {
  for (let cx = Math.max(Math.floor((X - 1) / cell), 0); cx <= Math.min(Math.floor((X + 1) / cell), dims[0] - 1); cx++)
    for (let cy = Math.max(Math.floor((Y - 1) / cell), 0); cy <= Math.min(Math.floor((Y + 1) / cell), dims[1] - 1); cy++)
      for (let cz = Math.max(Math.floor((Z - 1) / cell), 0); cz <= Math.min(Math.floor((Z + 1) / cell), dims[2] - 1); cz++)
        grid[(cx * dims[1] + cy) * dims[2] + cz] = 1;
}

// uint8 skip grid (bricks * B / cell per axis, x-major): 1 where a sample inside the cell can read a
// non-zero density
function skipGrid(level, cell) {
  const B = level.brickSize, [BX, BY, BZ] = level.bricks;
  const dims = level.bricks.map((b) => (b * B) / cell);
  const skip = { dims, grid: new Uint8Array(dims[0] * dims[1] * dims[2]) };
  const nonzero = Array.from({ length: 256 }, (_, q) => densityOf(level, q) > 0);
  const B3 = B * B * B;
  for (let bx = 0; bx < BX; bx++) for (let by = 0; by < BY; by++) for (let bz = 0; bz < BZ; bz++) {
    const brick = level.indirection[(bx * BY + by) * BZ + bz];
    if (brick < 0) continue;
    const voxels = level.density.subarray(brick * B3, (brick + 1) * B3);
    for (let v = 0; v < B3; v++) {
      if (nonzero[voxels[v]]) markVoxel(skip, cell, bx * B + Math.floor(v / (B * B)), by * B + (Math.floor(v / B) % B), bz * B + (v % B));
    }
  }
  return skip;
}

// Row-major 4x4 inverse of an affine row-major 4x4 (last row 0 0 0 1), float64.
function invertAffine(m) {
  const [a, b, c, d, e, f, g, h, i] = [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]];
  const det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g);
  const r = [(e * i - f * h) / det, (c * h - b * i) / det, (b * f - c * e) / det,
             (f * g - d * i) / det, (a * i - c * g) / det, (c * d - a * f) / det,
             (d * h - e * g) / det, (b * g - a * h) / det, (a * e - b * d) / det];
  const t = [m[3], m[7], m[11]];
  const out = new Float64Array(16);
  for (let row = 0; row < 3; row++) {
    for (let col = 0; col < 3; col++) out[row * 4 + col] = r[row * 3 + col];
    out[row * 4 + 3] = -(r[row * 3] * t[0] + r[row * 3 + 1] * t[1] + r[row * 3 + 2] * t[2]);
  }
  out[15] = 1;
  return out;
}

// Call visit(X, Y, Z) for every voxel of static `level` whose centre lies in `obj`'s region: the
// voxels vitrina/player/dynamic.py's merge_dynamic joins the object into (the voxel range of the
// region box's world bounds, then its in_region test at the centres in object space; float64 as there).
function regionVoxels(level, obj, visit) {
  const m = obj.transform, inv = invertAffine(m);
  const { regionBox: [rmin, rmax], regionDims: G, region } = obj.deformation;
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (let c = 0; c < 8; c++) {
    const p = [c & 4 ? rmax[0] : rmin[0], c & 2 ? rmax[1] : rmin[1], c & 1 ? rmax[2] : rmin[2]];
    for (let a = 0; a < 3; a++) {
      const w = m[a * 4] * p[0] + m[a * 4 + 1] * p[1] + m[a * 4 + 2] * p[2] + m[a * 4 + 3];
      lo[a] = Math.min(lo[a], w);
      hi[a] = Math.max(hi[a], w);
    }
  }
  const clip = (v, a) => Math.min(Math.max(v, 0), level.dims[a]);
  const i0 = lo.map((v, a) => clip(Math.floor((v - level.origin[a]) / level.voxelSize), a));
  const i1 = hi.map((v, a) => clip(Math.ceil((v - level.origin[a]) / level.voxelSize), a));
  const centre = (i, a) => level.origin[a] + (i + 0.5) * level.voxelSize;
  for (let X = i0[0]; X < i1[0]; X++) for (let Y = i0[1]; Y < i1[1]; Y++) for (let Z = i0[2]; Z < i1[2]; Z++) {
    const p = [centre(X, 0), centre(Y, 1), centre(Z, 2)];
    const cell = [0, 0, 0];
    let inside = true;
    for (let a = 0; a < 3 && inside; a++) {
      const o = inv[a * 4] * p[0] + inv[a * 4 + 1] * p[1] + inv[a * 4 + 2] * p[2] + inv[a * 4 + 3];
      const r = (o - rmin[a]) / (rmax[a] - rmin[a]);
      inside = r >= 0 && r < 1;
      cell[a] = Math.min(Math.max(Math.trunc(r * G[a]), 0), G[a] - 1);
    }
    if (inside && region[(cell[0] * G[1] + cell[1]) * G[2] + cell[2]]) visit(X, Y, Z);
  }
}

// Normalised clip time of an object at playback second s (vitrina/player/dynamic.py's clip_time:
// the clip loops loop_hz times a second), its two keyframes and the second one's weight, its gain.
function clipState(obj, seconds) {
  const x = seconds * obj.loopHz;
  const u = x - Math.floor(x); // Python's x % 1.0 (never negative)
  const K = obj.deformation.keyframes;
  const pos = u * (K - 1);
  const k0 = Math.min(Math.floor(pos), Math.max(K - 2, 0));
  const w = K > 1 ? pos - k0 : 0;
  const k1 = Math.min(k0 + 1, K - 1);
  const gains = obj.deformation.gain;
  const gain = gains ? gains[k0].map((g, c) => (1 - w) * g + w * gains[k1][c]) : [1, 1, 1];
  return { u, k0, k1, w, gain };
}

// max of a skip grid over blocks of MACRO^3 cells
function macroGrid({ dims, grid }) {
  const m = dims.map((n) => Math.ceil(n / MACRO));
  const out = new Uint8Array(m[0] * m[1] * m[2]);
  for (let x = 0; x < dims[0]; x++) for (let y = 0; y < dims[1]; y++) for (let z = 0; z < dims[2]; z++)
    if (grid[(x * dims[1] + y) * dims[2] + z]) {
      out[(Math.floor(x / MACRO) * m[1] + Math.floor(y / MACRO)) * m[2] + Math.floor(z / MACRO)] = 1;
    }
  return { dims: m, grid: out };
}

// Stack x-major grids (value at (x * DY + y) * DZ + z) along z of one 3D texture (x fastest in memory).
function stack(grids, Type) {
  const size = [Math.max(...grids.map((g) => g.dims[0])), Math.max(...grids.map((g) => g.dims[1])),
                grids.reduce((s, g) => s + g.dims[2], 0)];
  const data = new Type(size[0] * size[1] * size[2]);
  const offsets = [];
  let z0 = 0;
  for (const { dims, grid } of grids) {
    offsets.push(z0);
    for (let x = 0; x < dims[0]; x++) for (let y = 0; y < dims[1]; y++) for (let z = 0; z < dims[2]; z++)
      data[((z0 + z) * size[1] + y) * size[0] + x] = grid[(x * dims[1] + y) * dims[2] + z];
    z0 += dims[2];
  }
  return { size, data, offsets };
}

export class Renderer {
  constructor(gl, asset, marchSource) {
    this.gl = gl;
    this.asset = asset;
    this.march = compile(gl, FULLSCREEN_VS, marchSource);
    this.resample = compile(gl, FULLSCREEN_VS, withPass(marchSource, 'PASS_RESAMPLE'));
    this.allocate = compile(gl, FULLSCREEN_VS, withPass(marchSource, 'PASS_ALLOCATE'));
    this.present = compile(gl, FULLSCREEN_VS, PRESENT_FS);
    this.vao = gl.createVertexArray();
    this.target = null;
    this.uploadLevels();
    this.setTime(0);
  }

  uploadLevels() {
    const { gl, asset } = this;
    const levels = asset.levels, dynamic = asset.dynamic;
    // level slots: the static levels, then each dynamic object's canonical levels
    const canonicalFirst = [];
    const slots = levels.slice();
    for (const obj of dynamic) {
      canonicalFirst.push(slots.length);
      slots.push(...obj.levels);
    }
    const B = levels[0].brickSize, B3 = B * B * B;
    const total = slots.reduce((s, lv) => s + lv.brickCount, 0);
    // atlas of bricks, about cubic, within the 3D texture limit
    const side = Math.max(1, Math.ceil(Math.cbrt(total)));
    const atlas = [side, side, Math.max(1, Math.ceil(total / (side * side)))];
    const limit = gl.getParameter(gl.MAX_3D_TEXTURE_SIZE);
    if (atlas.some((a) => a * B > limit)) throw new Error(`the asset's ${total} bricks do not fit this GPU's 3D textures (${limit}^3)`);
    const size = atlas.map((a) => a * B);
    const pool = new Uint16Array(size[0] * size[1] * size[2] * 2);
    // view-dependent color (static levels only: the reader refuses it beside dynamic objects): the 9
    // codes of each voxel packed little-endian into the .x, .y, .z words of an RGBA32UI texel
    const hasView = levels.some((lv) => lv.viewCodes !== null);
    const viewPool = hasView ? new Uint32Array(size[0] * size[1] * size[2] * 4) : new Uint32Array(4);
    let first = 0;
    const firsts = slots.map((lv) => { const f = first; first += lv.brickCount; return f; });
    slots.forEach((lv, k) => {
      for (let b = 0; b < lv.brickCount; b++) {
        const id = firsts[k] + b;
        const ax = (id % atlas[0]) * B, ay = (Math.floor(id / atlas[0]) % atlas[1]) * B, az = Math.floor(id / (atlas[0] * atlas[1])) * B;
        for (let v = 0; v < B3; v++) {
          const x = Math.floor(v / (B * B)), y = Math.floor(v / B) % B, z = v % B;
          const texel = (((az + z) * size[1] + (ay + y)) * size[0] + (ax + x)) * 2;
          pool[texel] = lv.rgb[b * B3 + v];
          pool[texel + 1] = lv.density[b * B3 + v];
          if (hasView && lv.viewCodes) {
            const q = lv.viewCodes.subarray((b * B3 + v) * 9, (b * B3 + v) * 9 + 9);
            const w = texel * 2;
            viewPool[w] = (q[0] | (q[1] << 8) | (q[2] << 16) | (q[3] << 24)) >>> 0;
            viewPool[w + 1] = (q[4] | (q[5] << 8) | (q[6] << 16) | (q[7] << 24)) >>> 0;
            viewPool[w + 2] = q[8];
          }
        }
      }
    });
    const cells = levels.map((lv, k) => Math.max(B >> k, 1));
    const skips = levels.map((lv, k) => skipGrid(lv, cells[k]));
    // dynamic slots: static bricks holding a voxel centre in some region, (bx, by, bz, level) each;
    // those voxels count as occupied for skipping at every time (a superset of where the player's
    // merged levels have density at any one time, so skipping still changes no pixel)
    const slotOf = levels.map((lv) => new Int32Array(lv.indirection.length).fill(-1));
    const slotTable = [];
    levels.forEach((lv, k) => {
      const [, BY, BZ] = lv.bricks;
      for (const obj of dynamic) {
        regionVoxels(lv, obj, (X, Y, Z) => {
          markVoxel(skips[k], cells[k], X, Y, Z);
          const bx = Math.floor(X / B), by = Math.floor(Y / B), bz = Math.floor(Z / B);
          const b = (bx * BY + by) * BZ + bz;
          if (slotOf[k][b] < 0) {
            slotOf[k][b] = slotTable.length / 4;
            slotTable.push(bx, by, bz, k);
          }
        });
      }
    });
    const slotCount = slotTable.length / 4;
    const indirection = stack(slots.map((lv, k) => ({
      dims: lv.bricks, grid: lv.indirection.map((b) => (b < 0 ? -1 : b + firsts[k])),
    })), Int32Array);
    // second channel: the dynamic slot of each static brick, or -1
    const rg = new Int32Array(indirection.data.length * 2).fill(-1);
    indirection.data.forEach((v, i) => { rg[2 * i] = v; });
    levels.forEach((lv, k) => {
      const [BX, BY, BZ] = lv.bricks, z0 = indirection.offsets[k], [W, H] = indirection.size;
      for (let x = 0; x < BX; x++) for (let y = 0; y < BY; y++) for (let z = 0; z < BZ; z++)
        rg[(((z0 + z) * H + y) * W + x) * 2 + 1] = slotOf[k][(x * BY + y) * BZ + z];
    });
    const skip = stack(skips, Uint8Array), macro = stack(skips.map(macroGrid), Uint8Array);

    const densities = new Float32Array(256 * slots.length);
    slots.forEach((lv, k) => { for (let q = 0; q < 256; q++) densities[k * 256 + q] = densityOf(lv, q); });
    const maxSize = gl.getParameter(gl.MAX_TEXTURE_SIZE);
    const rows = (n) => Math.max(1, Math.ceil(n / ROW));
    if (rows(slotCount * B3) > maxSize) throw new Error(`the dynamic objects reach ${slotCount} bricks: too many for this GPU's textures`);
    const slotData = new Int32Array(ROW * rows(slotCount) * 4);
    slotData.set(slotTable);
    this.textures = {
      uPool: texture(gl, gl.RG16UI, gl.RG_INTEGER, gl.UNSIGNED_SHORT, size, pool),
      uView: texture(gl, gl.RGBA32UI, gl.RGBA_INTEGER, gl.UNSIGNED_INT, hasView ? size : [1, 1, 1], viewPool),
      uIndirection: texture(gl, gl.RG32I, gl.RG_INTEGER, gl.INT, indirection.size, rg),
      uSkip: texture(gl, gl.R8UI, gl.RED_INTEGER, gl.UNSIGNED_BYTE, skip.size, skip.data),
      uMacro: texture(gl, gl.R8UI, gl.RED_INTEGER, gl.UNSIGNED_BYTE, macro.size, macro.data),
      uDensity: texture(gl, gl.R32F, gl.RED, gl.FLOAT, [256, slots.length], densities),
      uSlots: texture(gl, gl.RGBA32I, gl.RGBA_INTEGER, gl.INT, [ROW, rows(slotCount)], slotData),
      uDynamicPool: renderTarget(gl, gl.RGBA32UI, [ROW, rows(slotCount * B3)]),
      uAllocated: renderTarget(gl, gl.R8UI, [ROW, rows(slotCount)]),
      ...this.uploadDeformations(),
    };
    const pad = (rows_, n, max = MAX_SLOTS) => rows_.concat(Array(max - rows_.length).fill(Array(n).fill(0))).flat();
    const common = (program) => {
      const u = program.uniforms;
      gl.useProgram(program.program);
      for (const [name, unit] of Object.entries(UNITS)) if (u[name]) gl.uniform1i(u[name], unit);
      gl.uniform2i(u.uAtlas, atlas[0], atlas[1]);
      gl.uniform1i(u.uBrickShift, Math.log2(B));
      gl.uniform3fv(u.uOrigin, pad(slots.map((lv) => lv.origin), 3));
      gl.uniform1fv(u.uVoxel, pad(slots.map((lv) => [lv.voxelSize]), 1));
      gl.uniform3iv(u.uBricks, pad(slots.map((lv) => lv.bricks), 3));
      gl.uniform1iv(u.uIndZ, pad(indirection.offsets.map((z) => [z]), 1));
      gl.uniform3iv(u.uRgbBits, pad(slots.map((lv) => lv.rgbBits), 3));
      gl.uniform3fv(u.uRgbMin, pad(slots.map((lv) => lv.rgbMin), 3));
      gl.uniform3fv(u.uRgbMax, pad(slots.map((lv) => lv.rgbMax), 3));
      gl.uniform1i(u.uSlotCount, slotCount);
      gl.uniform1i(u.uHasView, hasView ? 1 : 0);
      if (hasView) {  // per level k and channel c: the (x, y, z) coefficients' minimum and span
        const triples = (f) => levels.flatMap((lv) => [0, 1, 2].map((c) => [0, 1, 2].map((j) => f(lv, 3 * c + j))));
        const min = triples((lv, i) => (lv.viewMin ? lv.viewMin[i] : 0));
        const span = triples((lv, i) => (lv.viewMin ? lv.viewMax[i] - lv.viewMin[i] : 0));
        gl.uniform3fv(u.uViewMin, pad(min, 3, MAX_LEVELS * 3));
        gl.uniform3fv(u.uViewSpan, pad(span, 3, MAX_LEVELS * 3));
      }
      return u;
    };
    let u = common(this.march);
    gl.uniform1iv(u.uCell, pad(cells.map((c) => [c]), 1, MAX_LEVELS));
    gl.uniform3iv(u.uSkipDims, pad(skips.map((s) => s.dims), 3, MAX_LEVELS));
    gl.uniform1iv(u.uSkipZ, pad(skip.offsets.map((z) => [z]), 1, MAX_LEVELS));
    gl.uniform3iv(u.uMacroDims, pad(skips.map((s) => s.dims.map((n) => Math.ceil(n / MACRO))), 3, MAX_LEVELS));
    gl.uniform1iv(u.uMacroZ, pad(macro.offsets.map((z) => [z]), 1, MAX_LEVELS));
    if (asset.bands.length) gl.uniform2fv(u.uBand, asset.bands.flat());
    gl.uniform3fv(u.uBoxMin, asset.box[0]);
    gl.uniform3fv(u.uBoxMax, asset.box[1]);
    gl.uniform3fv(u.uBackground, asset.background);
    common(this.allocate);
    u = common(this.resample);
    gl.uniform3iv(u.uDims, pad(levels.map((lv) => lv.dims), 3, MAX_LEVELS));
    const obj = (f, n) => pad(dynamic.map(f), n, MAX_DYNAMIC);
    gl.uniform1i(u.uDynamicCount, dynamic.length);
    const inverse = new Float32Array(16 * MAX_DYNAMIC);
    dynamic.forEach((o, j) => {  // row major (the file's) -> column major (GLSL's)
      const inv = invertAffine(o.transform);
      for (let r = 0; r < 4; r++) for (let c = 0; c < 4; c++) inverse[j * 16 + c * 4 + r] = inv[r * 4 + c];
    });
    gl.uniformMatrix4fv(u.uWorldToObject, false, inverse);
    gl.uniform1fv(u.uScale, obj((o) => [o.scale], 1));
    gl.uniform3fv(u.uRegionMin, obj((o) => o.deformation.regionBox[0], 3));
    gl.uniform3fv(u.uRegionSize, obj((o) => o.deformation.regionBox[1].map((v, a) => v - o.deformation.regionBox[0][a]), 3));
    gl.uniform3iv(u.uRegionDims, obj((o) => o.deformation.regionDims, 3));
    gl.uniform1iv(u.uRegionZ, obj((o, j) => [this.deformations[j].regionZ], 1));
    gl.uniform3fv(u.uDeformMin, obj((o) => o.deformation.box[0], 3));
    gl.uniform3fv(u.uDeformSize, obj((o) => o.deformation.box[1].map((v, a) => v - o.deformation.box[0][a]), 3));
    gl.uniform3iv(u.uDeformDims, obj((o) => o.deformation.dims, 3));
    gl.uniform3fv(u.uDispMin, obj((o) => o.deformation.displacementMin, 3));
    gl.uniform3fv(u.uDispSpan, obj((o) => o.deformation.displacementMax.map((v, a) => v - o.deformation.displacementMin[a]), 3));
    gl.uniform1iv(u.uCanonical, obj((o, j) => [canonicalFirst[j]], 1));
    gl.uniform1iv(u.uCanonicalLevels, obj((o) => [o.levels.length], 1));
    this.slotCount = slotCount;
    const diagonal = Math.hypot(...asset.box[1].map((v, i) => v - asset.box[0][i]));
    this.maxIterations = Math.ceil(diagonal / levels[0].voxelSize) * 2 + 16;
    this.stats = { bricks: total, dynamicBricks: slotCount,
                   textureBytes: pool.byteLength + rg.byteLength + skip.data.byteLength + macro.data.byteLength + slotCount * B3 * 16 };
  }

  // Every dynamic object's displacement grids and region cells, each stacked along z of one 3D
  // texture as the file stores them (x slowest: texel (z, y, x + offset)); this.deformations gets
  // each object's offsets. Without dynamic objects, 1-texel stand-ins.
  uploadDeformations() {
    const { gl } = this;
    const dynamic = this.asset.dynamic.map((o) => o.deformation);
    const limit = gl.getParameter(gl.MAX_3D_TEXTURE_SIZE);
    let dispZ = 0, regionZ = 0;
    this.deformations = dynamic.map((d) => {
      const at = { dispZ, regionZ };
      dispZ += d.keyframes * d.dims[0];
      regionZ += d.regionDims[0];
      return at;
    });
    const dispSize = [Math.max(1, ...dynamic.map((d) => d.dims[2])), Math.max(1, ...dynamic.map((d) => d.dims[1])), Math.max(1, dispZ)];
    const regionSize = [Math.max(1, ...dynamic.map((d) => d.regionDims[2])), Math.max(1, ...dynamic.map((d) => d.regionDims[1])), Math.max(1, regionZ)];
    if ([...dispSize, ...regionSize].some((n) => n > limit)) {
      throw new Error(`the dynamic objects' displacement grids (${dispZ} keyframe slices) do not fit this GPU's 3D textures (${limit})`);
    }
    const displacement = texture(gl, gl.RGB8UI, gl.RGB_INTEGER, gl.UNSIGNED_BYTE, dispSize, null);
    const region = texture(gl, gl.R8UI, gl.RED_INTEGER, gl.UNSIGNED_BYTE, regionSize, null);
    dynamic.forEach((d, j) => {
      gl.bindTexture(gl.TEXTURE_3D, displacement.tex);
      gl.texSubImage3D(gl.TEXTURE_3D, 0, 0, 0, this.deformations[j].dispZ, d.dims[2], d.dims[1], d.keyframes * d.dims[0],
                       gl.RGB_INTEGER, gl.UNSIGNED_BYTE, d.displacement);
      gl.bindTexture(gl.TEXTURE_3D, region.tex);
      gl.texSubImage3D(gl.TEXTURE_3D, 0, 0, 0, this.deformations[j].regionZ, d.regionDims[2], d.regionDims[1], d.regionDims[0],
                       gl.RED_INTEGER, gl.UNSIGNED_BYTE, d.region);
    });
    return { uDisplacement: displacement, uRegion: region };
  }

  // bind the textures `program` samples (and only those: one may be the current render target)
  bindTextures(program) {
    const { gl } = this;
    for (const [name, unit] of Object.entries(UNITS)) {
      if (!program.uniforms[name]) continue;
      gl.activeTexture(gl.TEXTURE0 + unit);
      gl.bindTexture(this.textures[name].target, this.textures[name].tex);
    }
  }

  // Show the dynamic objects at playback second `seconds` (each loops at its loop_hz): their
  // keyframes and gains for that time, then the resample and allocate passes. Returns each object's
  // state ({u, k0, k1, w, gain}, see clipState).
  setTime(seconds) {
    const { gl } = this;
    this.seconds = seconds;
    const states = this.asset.dynamic.map((o) => clipState(o, seconds));
    if (!this.slotCount) return states;
    const u = this.resample.uniforms;
    gl.useProgram(this.resample.program);
    const pad = (rows_, n) => rows_.concat(Array(MAX_DYNAMIC - rows_.length).fill(Array(n).fill(0))).flat();
    gl.uniform2iv(u.uKeyZ, pad(this.asset.dynamic.map((o, j) => [0, 1].map((e) =>
      this.deformations[j].dispZ + (e ? states[j].k1 : states[j].k0) * o.deformation.dims[0])), 2));
    gl.uniform1fv(u.uKeyW, pad(states.map((s) => [s.w]), 1));
    gl.uniform3fv(u.uGain, pad(states.map((s) => s.gain), 3));
    gl.disable(gl.DEPTH_TEST);
    gl.disable(gl.BLEND);
    gl.bindVertexArray(this.vao);
    for (const [program, name] of [[this.resample, 'uDynamicPool'], [this.allocate, 'uAllocated']]) {
      const target = this.textures[name];
      gl.useProgram(program.program);
      this.bindTextures(program);
      gl.bindFramebuffer(gl.FRAMEBUFFER, target.framebuffer);
      gl.viewport(0, 0, ...target.size);
      gl.drawArrays(gl.TRIANGLES, 0, 3);
    }
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    return states;
  }

  // the offscreen march target: color (RGBA8) and samples per ray (R32UI), at least width x height
  ensureTarget(width, height) {
    const { gl } = this;
    if (this.target && this.target.width >= width && this.target.height >= height) return this.target;
    const w = Math.max(width, this.target ? this.target.width : 0), h = Math.max(height, this.target ? this.target.height : 0);
    if (this.target) {
      gl.deleteFramebuffer(this.target.framebuffer);
      gl.deleteTexture(this.target.color);
      gl.deleteTexture(this.target.samples);
    }
    const color = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, color);
    gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA8, w, h);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    const samples = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, samples);
    gl.texStorage2D(gl.TEXTURE_2D, 1, gl.R32UI, w, h);
    const framebuffer = gl.createFramebuffer();
    gl.bindFramebuffer(gl.FRAMEBUFFER, framebuffer);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, color, 0);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT1, gl.TEXTURE_2D, samples, 0);
    gl.drawBuffers([gl.COLOR_ATTACHMENT0, gl.COLOR_ATTACHMENT1]);
    this.target = { framebuffer, color, samples, width: w, height: h };
    return this.target;
  }

  // March one view. camera: {c2w: 16 numbers column-major (OpenGL camera-to-world, scene space),
  // fx, fy, cx, cy: pixels of a width x height image}; the march runs at scale * that size.
  // options: {skip, earlyStop, lod} as the player's RenderConfig. Returns the march size.
  marchView(camera, width, height, scale = 1, options = {}) {
    const { gl } = this;
    const w = Math.max(1, Math.round(width * scale)), h = Math.max(1, Math.round(height * scale));
    const sx = w / width, sy = h / height;
    const target = this.ensureTarget(w, h);
    const u = this.march.uniforms;
    gl.bindFramebuffer(gl.FRAMEBUFFER, target.framebuffer);
    gl.viewport(0, 0, w, h);
    gl.disable(gl.DEPTH_TEST);
    gl.disable(gl.BLEND);
    gl.useProgram(this.march.program);
    this.bindTextures(this.march);
    gl.uniformMatrix4fv(u.uCameraToWorld, false, camera.c2w);
    gl.uniform4f(u.uIntrinsics, camera.fx * sx, camera.fy * sy, camera.cx * sx, camera.cy * sy);
    gl.uniform4f(u.uViewport, 0, 0, w, h);
    gl.uniform1f(u.uStep, (options.stepRatio ?? 1) * this.asset.levels[0].voxelSize);
    gl.uniform1f(u.uEarlyStop, options.earlyStop ?? 0.05);
    gl.uniform1i(u.uSkipEmpty, options.skip ?? true ? 1 : 0);
    gl.uniform1i(u.uBands, options.lod ?? true ? this.asset.bands.length : 0);
    gl.uniform1i(u.uMaxIterations, this.maxIterations);
    gl.bindVertexArray(this.vao);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    return { width: w, height: h };
  }

  // Upscale the last march (size w x h) into viewport [x, y, width, height] of framebuffer (null: canvas).
  presentView(framebuffer, viewport, march) {
    const { gl } = this;
    gl.bindFramebuffer(gl.FRAMEBUFFER, framebuffer);
    gl.viewport(...viewport);
    gl.useProgram(this.present.program);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.target.color);
    gl.uniform1i(this.present.uniforms.uImage, 0);
    gl.uniform4f(this.present.uniforms.uViewport, ...viewport);
    gl.uniform2f(this.present.uniforms.uExtent, march.width / this.target.width, march.height / this.target.height);
    gl.bindVertexArray(this.vao);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
  }

  // The last march's pixels, top row first: {rgba: Uint8Array (h * w * 4), samples: Uint32Array (h * w)}.
  readMarch(march) {
    const { gl } = this;
    const { width: w, height: h } = march;
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, this.target.framebuffer);
    gl.readBuffer(gl.COLOR_ATTACHMENT0);
    const rgba = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, rgba);
    gl.readBuffer(gl.COLOR_ATTACHMENT1);
    const raw = new Uint32Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA_INTEGER, gl.UNSIGNED_INT, raw);
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, null);
    const flipped = new Uint8Array(w * h * 4), samples = new Uint32Array(w * h);
    for (let row = 0; row < h; row++) {
      flipped.set(rgba.subarray((h - 1 - row) * w * 4, (h - row) * w * 4), row * w * 4);
      for (let x = 0; x < w; x++) samples[row * w + x] = raw[((h - 1 - row) * w + x) * 4];
    }
    return { rgba: flipped, samples };
  }

  // Mean samples per ray of the last march (a blocking read: for the HUD, once in a while).
  samplesPerRay(march) {
    const { samples } = this.readMarch(march);
    return samples.reduce((s, v) => s + v, 0) / samples.length;
  }

  // Wait until the GPU has finished everything issued so far (for timings).
  finish() {
    const { gl } = this;
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, this.target.framebuffer);
    gl.readBuffer(gl.COLOR_ATTACHMENT0);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array(4));
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, null);
  }
}
