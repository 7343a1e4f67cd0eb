// The WebGL2 side of the viewer: the asset's levels as textures (raw quantized codes, decoded in the
// shader as the player decodes them), the skip hierarchy derived at load as the player derives it
// (vitrina/player/scene.py: skip_cell, skip_grid, macro_grid), and one march pass per view into an
// offscreen target at the resolution scale, then an upscale into the view's viewport.

import { MAX_LEVELS } from './asset.js';

const MACRO = 4; // skip cells per macro cell and axis, as the player's MACRO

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

// a texture read with texelFetch only; size [w, h] (2D) or [w, h, d] (3D), x fastest in data
function texture(gl, internal, format, type, size, data) {
  const target = size.length === 3 ? gl.TEXTURE_3D : gl.TEXTURE_2D;
  const tex = gl.createTexture();
  gl.bindTexture(target, tex);
  gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  if (size.length === 3) {
    gl.texStorage3D(target, 1, internal, ...size);
    gl.texSubImage3D(target, 0, 0, 0, 0, ...size, format, type, data);
  } else {
    gl.texStorage2D(target, 1, internal, ...size);
    gl.texSubImage2D(target, 0, 0, 0, ...size, format, type, data);
  }
  return { target, tex };
}

// Density a code decodes to (eq. 16), as vitrina.quantize.dequantize_density (float64, then float32)
function densityOf(level, q) {
  const lo = level.densityMin ** level.gamma, hi = level.densityMax ** level.gamma;
  return Math.max(lo + (q / 255) * (hi - lo), 0) ** (1 / level.gamma);
}

// uint8 skip grid (bricks * B / cell per axis, x-major): 1 where a sample inside the cell can read a
// non-zero density; trilinear reads reach one voxel beyond the cell, so voxel X marks every cell c
// with c * cell - 1 <= X <= (c + 1) * cell (per axis).
function skipGrid(level, cell) {
  const B = level.brickSize, [BX, BY, BZ] = level.bricks;
  const dims = level.bricks.map((b) => (b * B) / cell);
  const grid = new Uint8Array(dims[0] * dims[1] * dims[2]);
  const nonzero = Array.from({ length: 256 }, (_, q) => densityOf(level, q) > 0);
  const B3 = B * B * B;
  for (let bx = 0; bx < BX; bx++) for (let by = 0; by < BY; by++) for (let bz = 0; bz < BZ; bz++) {
    const brick = level.indirection[(bx * BY + by) * BZ + bz];
    if (brick < 0) continue;
    const voxels = level.density.subarray(brick * B3, (brick + 1) * B3);
    for (let v = 0; v < B3; v++) {
      if (!nonzero[voxels[v]]) continue;
      const X = bx * B + Math.floor(v / (B * B)), Y = by * B + (Math.floor(v / B) % B), Z = bz * B + (v % B);
      for (let cx = Math.max(Math.floor((X - 1) / cell), 0); cx <= Math.min(Math.floor((X + 1) / cell), dims[0] - 1); cx++)
        for (let cy = Math.max(Math.floor((Y - 1) / cell), 0); cy <= Math.min(Math.floor((Y + 1) / cell), dims[1] - 1); cy++)
          for (let cz = Math.max(Math.floor((Z - 1) / cell), 0); cz <= Math.min(Math.floor((Z + 1) / cell), dims[2] - 1); cz++)
            grid[(cx * dims[1] + cy) * dims[2] + cz] = 1;
    }
  }
  return { dims, grid };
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
    this.present = compile(gl, FULLSCREEN_VS, PRESENT_FS);
    this.vao = gl.createVertexArray();
    this.target = null;
    this.uploadLevels();
  }

  uploadLevels() {
    const { gl, asset } = this;
    const levels = asset.levels;
    const B = levels[0].brickSize, B3 = B * B * B;
    const total = levels.reduce((s, lv) => s + lv.brickCount, 0);
    // atlas of bricks, about cubic, within the 3D texture limit
    const side = Math.max(1, Math.ceil(Math.cbrt(total)));
    const atlas = [side, side, Math.max(1, Math.ceil(total / (side * side)))];
    const limit = gl.getParameter(gl.MAX_3D_TEXTURE_SIZE);
    if (atlas.some((a) => a * B > limit)) throw new Error(`the asset's ${total} bricks do not fit this GPU's 3D textures (${limit}^3)`);
    const size = atlas.map((a) => a * B);
    const pool = new Uint16Array(size[0] * size[1] * size[2] * 2);
    let first = 0;
    const firsts = levels.map((lv) => { const f = first; first += lv.brickCount; return f; });
    levels.forEach((lv, k) => {
      for (let b = 0; b < lv.brickCount; b++) {
        const id = firsts[k] + b;
        const ax = (id % atlas[0]) * B, ay = (Math.floor(id / atlas[0]) % atlas[1]) * B, az = Math.floor(id / (atlas[0] * atlas[1])) * B;
        for (let v = 0; v < B3; v++) {
          const x = Math.floor(v / (B * B)), y = Math.floor(v / B) % B, z = v % B;
          const texel = (((az + z) * size[1] + (ay + y)) * size[0] + (ax + x)) * 2;
          pool[texel] = lv.rgb[b * B3 + v];
          pool[texel + 1] = lv.density[b * B3 + v];
        }
      }
    });
    const indirection = stack(levels.map((lv, k) => ({
      dims: lv.bricks, grid: lv.indirection.map((b) => (b < 0 ? -1 : b + firsts[k])),
    })), Int32Array);
    const cells = levels.map((lv, k) => Math.max(B >> k, 1));
    const skips = levels.map((lv, k) => skipGrid(lv, cells[k]));
    const skip = stack(skips, Uint8Array), macro = stack(skips.map(macroGrid), Uint8Array);

    const densities = new Float32Array(256 * levels.length);
    levels.forEach((lv, k) => { for (let q = 0; q < 256; q++) densities[k * 256 + q] = densityOf(lv, q); });
    this.textures = {
      uPool: texture(gl, gl.RG16UI, gl.RG_INTEGER, gl.UNSIGNED_SHORT, size, pool),
      uIndirection: texture(gl, gl.R32I, gl.RED_INTEGER, gl.INT, indirection.size, indirection.data),
      uSkip: texture(gl, gl.R8UI, gl.RED_INTEGER, gl.UNSIGNED_BYTE, skip.size, skip.data),
      uMacro: texture(gl, gl.R8UI, gl.RED_INTEGER, gl.UNSIGNED_BYTE, macro.size, macro.data),
      uDensity: texture(gl, gl.R32F, gl.RED, gl.FLOAT, [256, levels.length], densities),
    };
    const u = this.march.uniforms;
    gl.useProgram(this.march.program);
    Object.keys(this.textures).forEach((name, unit) => gl.uniform1i(u[name], unit));
    gl.uniform2i(u.uAtlas, atlas[0], atlas[1]);
    gl.uniform1i(u.uBrickShift, Math.log2(B));
    const pad = (rows, n) => rows.concat(Array(MAX_LEVELS - rows.length).fill(Array(n).fill(0))).flat();
    gl.uniform3fv(u.uOrigin, pad(levels.map((lv) => lv.origin), 3));
    gl.uniform1fv(u.uVoxel, pad(levels.map((lv) => [lv.voxelSize]), 1));
    gl.uniform3iv(u.uBricks, pad(levels.map((lv) => lv.bricks), 3));
    gl.uniform1iv(u.uIndZ, pad(indirection.offsets.map((z) => [z]), 1));
    gl.uniform1iv(u.uCell, pad(cells.map((c) => [c]), 1));
    gl.uniform3iv(u.uSkipDims, pad(skips.map((s) => s.dims), 3));
    gl.uniform1iv(u.uSkipZ, pad(skip.offsets.map((z) => [z]), 1));
    gl.uniform3iv(u.uMacroDims, pad(skips.map((s) => s.dims.map((n) => Math.ceil(n / MACRO))), 3));
    gl.uniform1iv(u.uMacroZ, pad(macro.offsets.map((z) => [z]), 1));
    gl.uniform3iv(u.uRgbBits, pad(levels.map((lv) => lv.rgbBits), 3));
    gl.uniform3fv(u.uRgbMin, pad(levels.map((lv) => lv.rgbMin), 3));
    gl.uniform3fv(u.uRgbMax, pad(levels.map((lv) => lv.rgbMax), 3));
    if (asset.bands.length) gl.uniform2fv(u.uBand, asset.bands.flat());
    gl.uniform3fv(u.uBoxMin, asset.box[0]);
    gl.uniform3fv(u.uBoxMax, asset.box[1]);
    gl.uniform3fv(u.uBackground, asset.background);
    const diagonal = Math.hypot(...asset.box[1].map((v, i) => v - asset.box[0][i]));
    this.maxIterations = Math.ceil(diagonal / levels[0].voxelSize) * 2 + 16;
    this.stats = { bricks: total, textureBytes: pool.byteLength + indirection.data.byteLength + skip.data.byteLength + macro.data.byteLength };
  }

  // the offscreen march target: colour (RGBA8) and samples per ray (R32UI), at least width x height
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
    Object.values(this.textures).forEach(({ target, tex }, unit) => {
      gl.activeTexture(gl.TEXTURE0 + unit);
      gl.bindTexture(target, tex);
    });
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
