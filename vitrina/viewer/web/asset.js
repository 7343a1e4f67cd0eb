// Reading a .vitrina file (docs/asset-format.md) into typed-array views, with the checks that keep
// every index the shader computes inside its texture. Mirrors vitrina/asset.py's parse_asset: the
// static object, and the dynamic objects (kind "dynamic": canonical levels, per-keyframe displacement
// grids, region grid, transform, loop rate) that vitrina/player/dynamic.py animates.

const MAGIC = 0x4e525456; // "VTRN" read as a little-endian uint32
const READABLE_VERSIONS = [1, 2]; // version 1: the same layout without the CRC chunk
const CHUNK_JSON = 0x4e4f534a; // "JSON"
const CHUNK_BIN = 0x004e4942; // "BIN\0"
const CHUNK_CRC = 0x00435243; // "CRC\0"
const ALIGN = 16;
const MAX_DIM = 4096;
export const MAX_LEVELS = 8;
export const MAX_DYNAMIC = 4; // dynamic objects drawn at once (the shader's uniform arrays)
export const MAX_SLOTS = 16; // static levels + the canonical levels the dynamic objects read (ditto)
const MAX_KEYFRAMES = 256;
const MAX_DEFORMATION_DIM = 256;
const MAX_VIEW = 1e3; // |view-dependence coefficient| bound, as vitrina/asset.py
// 3D texture side the viewer needs at most (that of common WebGL2 GPUs); vitrina/viewer/server.py
// refuses at start what exceeds it, by the same rules (textureSides)
export const MAX_TEXTURE_3D = 2048;

export class AssetError extends Error {}

// CRC-32 as zlib's (reflected polynomial 0xEDB88320), the checksum of the CRC chunk
const CRC_TABLE = (() => {
  const table = new Uint32Array(256);
  for (let n = 0; n < 256; n++) {
    let c = n;
    for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
    table[n] = c >>> 0;
  }
  return table;
})();

export function crc32(bytes) {
  let c = 0xffffffff;
  for (let i = 0; i < bytes.length; i++) c = CRC_TABLE[(c ^ bytes[i]) & 0xff] ^ (c >>> 8);
  return (c ^ 0xffffffff) >>> 0;
}

const sizeText = (n) => (n >= 2 ** 20 ? `${(n / 2 ** 20).toFixed(1)} MiB` : `${n} bytes`);

function check(condition, message) {
  if (!condition) throw new AssetError(message);
}

function finite(v, where) {
  check(typeof v === 'number' && Number.isFinite(v), `${where} must be a finite number`);
  return v;
}

function vec(v, n, where) {
  check(Array.isArray(v) && v.length === n, `${where} must be a list of ${n}`);
  return v.map((x, i) => finite(x, `${where}[${i}]`));
}

function ints(v, n, where, lo, hi) {
  return vec(v, n, where).map((x, i) => {
    check(Number.isInteger(x) && x >= lo && x <= hi, `${where}[${i}] = ${x} is outside [${lo}, ${hi}]`);
    return x;
  });
}

function view(bin, views, index, Type, count, where) {
  check(Number.isInteger(index) && index >= 0 && index < views.length, `${where}: no buffer view ${index}`);
  const { offset, length } = views[index];
  const needed = count * Type.BYTES_PER_ELEMENT;
  check(needed <= bin.length, `${where}: its shape needs ${sizeText(needed)}, more than the file's whole BIN data ` +
        `(${sizeText(bin.length)}): the file is damaged or was not written by vitrina bake`);
  check(length === needed, `${where}: view ${index} holds ${length} bytes, its shape needs ${needed}`);
  return new Type(bin.buffer, bin.byteOffset + offset, count);
}

function level(d, bin, views, box, where, boxName = 'the scene box') {
  check(d && typeof d === 'object', `${where} must be a JSON object`);
  const voxelSize = finite(d.voxel_size, `${where}.voxel_size`);
  check(voxelSize > 0, `${where}.voxel_size must be positive`);
  const origin = vec(d.origin, 3, `${where}.origin`);
  const dims = ints(d.dims, 3, `${where}.dims`, 1, MAX_DIM);
  const brickSize = ints([d.brick_size], 1, `${where}.brick_size`, 1, 64)[0];
  check((brickSize & (brickSize - 1)) === 0, `${where}.brick_size ${brickSize} is not a power of two`);
  const bricks = ints(d.bricks, 3, `${where}.bricks`, 1, MAX_DIM);
  check(bricks.every((b, i) => b === Math.ceil(dims[i] / brickSize)), `${where}.bricks does not match dims / brick size`);
  const extent = box[1].map((v, i) => v - box[0][i]);
  const tol = 1e-4 * Math.max(...extent);
  for (let i = 0; i < 3; i++) {
    const lo = origin[i], hi = origin[i] + dims[i] * voxelSize;
    check(lo <= box[0][i] + tol && hi >= box[1][i] - tol && hi - lo <= extent[i] + voxelSize + tol,
          `${where} does not cover ${boxName}`);
  }
  const nBricks = bricks[0] * bricks[1] * bricks[2];
  const brickCount = ints([d.brick_count], 1, `${where}.brick_count`, 0, nBricks)[0];
  const rgbBits = ints(d.rgb_bits, 3, `${where}.rgb_bits`, 1, 8);
  check(rgbBits[0] + rgbBits[1] + rgbBits[2] <= 16, `${where}.rgb_bits do not fit 16 bits`);
  const rgbMin = vec(d.rgb_min, 3, `${where}.rgb_min`), rgbMax = vec(d.rgb_max, 3, `${where}.rgb_max`);
  const gamma = finite(d.density_gamma, `${where}.density_gamma`);
  check(gamma >= 0.05 && gamma <= 20, `${where}.density_gamma is outside [0.05, 20]`);
  const densityMin = finite(d.density_min, `${where}.density_min`);
  const densityMax = finite(d.density_max, `${where}.density_max`);
  check(densityMin >= 0 && densityMin <= densityMax && rgbMin.every((v, i) => v <= rgbMax[i]),
        `${where}: a quantization minimum exceeds its maximum`);
  const voxels = brickCount * brickSize ** 3;
  const indirection = view(bin, views, d.indirection, Int32Array, nBricks, `${where}.indirection`);
  for (const b of indirection) check(b >= -1 && b < brickCount, `${where}.indirection points outside the pool`);
  // optional view-dependent color: 9 uint8 coefficients a voxel, each min + q / 255 * (max - min)
  let viewCodes = null, viewMin = null, viewMax = null;
  if ('view' in d) {
    viewMin = vec(d.view_min, 9, `${where}.view_min`);
    viewMax = vec(d.view_max, 9, `${where}.view_max`);
    check(viewMin.every((v, i) => Math.abs(v) <= MAX_VIEW && Math.abs(viewMax[i]) <= MAX_VIEW && v <= viewMax[i]),
          `${where}: a view_min exceeds its view_max, or one is outside [-${MAX_VIEW}, ${MAX_VIEW}]`);
    viewCodes = view(bin, views, d.view, Uint8Array, voxels * 9, `${where}.view`);
  }
  return {
    voxelSize, origin, dims, brickSize, bricks, brickCount, indirection,
    rgb: view(bin, views, d.rgb, Uint16Array, voxels, `${where}.rgb`),
    density: view(bin, views, d.density, Uint8Array, voxels, `${where}.density`),
    rgbBits, rgbMin, rgbMax, gamma, densityMin, densityMax, viewCodes, viewMin, viewMax,
  };
}

function boxOf(v, where) {
  check(Array.isArray(v) && v.length === 2, `${where} must be [min, max]`);
  const b = v.map((c, i) => vec(c, 3, `${where}[${i}]`));
  check(b[0].every((x, i) => x < b[1][i]), `${where} must have min < max on every axis`);
  return b;
}

// An object's LOD levels (fine to coarse) covering `box`, and its bands: what static and dynamic
// objects share (vitrina/asset.py's _static).
function levelsOf(o, bin, views, box, where) {
  check(Array.isArray(o.levels) && o.levels.length >= 1 && o.levels.length <= MAX_LEVELS,
        `${where} needs 1 to ${MAX_LEVELS} levels`);
  const boxName = where === 'static' ? 'the scene box' : `${where}.box`;
  const levels = o.levels.map((d, k) => level(d, bin, views, box, `${where}.levels[${k}]`, boxName));
  levels.forEach((lv, k) => {
    check(Math.abs(lv.voxelSize / (levels[0].voxelSize * 2 ** k) - 1) < 1e-5, `${where}.levels[${k}].voxel_size must be 2^${k} times level 0's`);
  });
  check(Array.isArray(o.lod_bands) && o.lod_bands.length === levels.length - 1,
        `${where}.lod_bands must hold ${levels.length - 1} [start, end] pairs`);
  const bands = o.lod_bands.map((b, k) => vec(b, 2, `${where}.lod_bands[${k}]`));
  const edges = bands.flat();
  check(edges.every((e, i) => e >= 0 && (i === 0 || e >= edges[i - 1])), `${where}.lod_bands must be increasing`);
  return { levels, bands };
}

// A dynamic object (docs/asset-format.md, "Dynamic objects"): {name, transform (object -> world,
// 16 numbers row major), scale (cbrt of its 3x3's determinant), box, levels, timeRange, loopHz,
// deformation: {keyframes, box, dims, displacement (Uint8Array K*DX*DY*DZ*3), displacementMin/Max,
// regionBox, regionDims, region (Uint8Array GX*GY*GZ), gain (K triples, or null)}}.
function dynamicObject(o, bin, views, where) {
  check(typeof o.name === 'string', `${where}.name must be a string`);
  const box = boxOf(o.box, `${where}.box`);
  const { levels, bands } = levelsOf(o, bin, views, box, where);
  check(levels.every((lv) => lv.viewCodes === null), `${where}: a dynamic object's levels cannot have view-dependent color`);
  const transform = vec(o.transform, 16, `${where}.transform`);
  // the player maps world samples into the object by the inverse transform and divides density by
  // the scale; a projective last row or a mirroring (det <= 0) has no meaning there
  const [a, b, c, , d, e, f, , g, h, i] = transform;
  const det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g);
  check(transform.slice(12).every((v, k) => v === (k === 3 ? 1 : 0)) && det > 1e-12,
        `${where}.transform must be a similarity s*R|t with s > 0 (last row 0 0 0 1)`);
  const timeRange = vec(o.time_range, 2, `${where}.time_range`);
  check(timeRange[0] < timeRange[1], `${where}.time_range must be increasing`);
  const loopHz = finite(o.loop_hz, `${where}.loop_hz`);
  check(loopHz >= 1e-6 && loopHz <= 1e3, `${where}.loop_hz ${loopHz} is outside [1e-6, 1000]`);
  const w = `${where}.deformation`;
  const df = o.deformation;
  check(df && typeof df === 'object', `${w} must be a JSON object`);
  check(df.type === 'displacement_grids', `${w}.type must be 'displacement_grids'`);
  const keyframes = ints([df.keyframes], 1, `${w}.keyframes`, 1, MAX_KEYFRAMES)[0];
  const dims = ints(df.dims, 3, `${w}.dims`, 2, MAX_DEFORMATION_DIM);
  const regionDims = ints(df.region_dims, 3, `${w}.region_dims`, 1, MAX_DEFORMATION_DIM);
  const displacementMin = vec(df.displacement_min, 3, `${w}.displacement_min`);
  const displacementMax = vec(df.displacement_max, 3, `${w}.displacement_max`);
  check(displacementMin.every((v, k) => v <= displacementMax[k]), `${w}: a displacement minimum exceeds its maximum`);
  const count = keyframes * dims[0] * dims[1] * dims[2] * 3;
  const displacement = view(bin, views, df.displacement, Uint8Array, count, `${w}.displacement`);
  const region = view(bin, views, df.region, Uint8Array, regionDims[0] * regionDims[1] * regionDims[2], `${w}.region`);
  let gain = null;
  if (df.gain !== null) {
    check(Array.isArray(df.gain) && df.gain.length === keyframes, `${w}.gain must be null or ${keyframes} triples`);
    gain = df.gain.map((v, k) => vec(v, 3, `${w}.gain[${k}]`));
    check(gain.flat().every((v) => v >= 0 && v <= 16), `${w}.gain must lie in [0, 16]`);
  }
  return {
    name: o.name, transform, scale: Math.cbrt(det), box, levels, bands, timeRange, loopHz,
    deformation: { keyframes, box: boxOf(df.box, `${w}.box`), dims, displacement, displacementMin, displacementMax,
                   regionBox: boxOf(df.region_box, `${w}.region_box`), regionDims, region, gain },
  };
}

// ArrayBuffer -> {box, background, levels (fine to coarse), bands, dynamic (dynamic objects, see
// dynamicObject), skipped (names of objects this viewer does not draw: kinds it does not know, or
// dynamic objects beyond what its shader holds)}; throws AssetError with one line naming the problem.
export function parseAsset(buffer) {
  const bytes = new Uint8Array(buffer);
  const dv = new DataView(buffer);
  check(bytes.length >= 12 && dv.getUint32(0, true) === MAGIC, "not a vitrina asset (no 'VTRN' magic at the start)");
  const version = dv.getUint32(4, true);
  check(READABLE_VERSIONS.includes(version),
        `asset format version ${version}; this viewer reads versions ${READABLE_VERSIONS.join(', ')} (re-bake the run, or update vitrina)`);
  check(dv.getUint32(8, true) === bytes.length,
        `the header says ${dv.getUint32(8, true)} bytes but the file has ${bytes.length} (truncated or damaged)`);
  const kinds = [[CHUNK_JSON, 'JSON'], [CHUNK_BIN, 'BIN']];
  if (version > 1) kinds.push([CHUNK_CRC, 'CRC']);
  let pos = 12;
  const chunks = [];
  for (const [type, name] of kinds) {
    check(pos + 8 <= bytes.length, `the file ends before the ${name} chunk`);
    const length = dv.getUint32(pos, true);
    check(dv.getUint32(pos + 4, true) === type, `the chunk at byte ${pos} is not ${name}`);
    pos += 8;
    check(length <= bytes.length - pos, `the ${name} chunk claims ${length} bytes, past the end of the file`);
    chunks.push(bytes.subarray(pos, pos + length));
    pos += length;
  }
  check(pos === bytes.length, `stray bytes after the ${kinds[kinds.length - 1][1]} chunk`);
  const [jsonBytes, bin, crcs] = chunks;
  check(bin.byteOffset % ALIGN === 0, 'the BIN chunk is not 16-byte aligned');
  if (version > 1) {
    check(crcs.length === 8, `the CRC chunk holds ${crcs.length} bytes, not 8`);
    [['JSON', jsonBytes], ['BIN', bin]].forEach(([name, data], i) => {
      check(crc32(data) === dv.getUint32(crcs.byteOffset + 4 * i, true),
            `${name} chunk checksum mismatch (CRC-32): the file is damaged (bit rot or a truncated copy); bake it again`);
    });
  }
  let doc;
  try {
    doc = JSON.parse(new TextDecoder('utf-8', { fatal: true }).decode(jsonBytes));
  } catch (e) {
    throw new AssetError(`the JSON chunk is not valid UTF-8 JSON (${e.message})`);
  }
  // the header's version decides the layout; the JSON's copy need only name a version this reader knows
  check(doc && doc.asset && doc.asset.format === 'vitrina' && READABLE_VERSIONS.includes(doc.asset.version),
        `the JSON's asset.format/version are not 'vitrina'/${READABLE_VERSIONS.join(' or ')}`);
  check(Array.isArray(doc.views), 'views must be a list');
  const views = doc.views.map((v, i) => {
    const [offset, length] = ints([v && v.offset, v && v.length], 2, `views[${i}]`, 0, bin.length);
    check(offset % ALIGN === 0 && offset + length <= bin.length, `views[${i}] lies outside the BIN data or is not aligned`);
    return { offset, length };
  });
  check(doc.scene && Array.isArray(doc.scene.box) && doc.scene.box.length === 2, 'scene.box must be [min, max]');
  const box = doc.scene.box.map((c, i) => vec(c, 3, `scene.box[${i}]`));
  check(box[0].every((v, i) => v < box[1][i]), 'scene.box must have min < max on every axis');
  const background = vec(doc.scene.background, 3, 'scene.background');
  check(background.every((v) => v >= 0 && v <= 1), 'scene.background must lie in [0, 1]');
  check(Array.isArray(doc.objects), 'objects must be a list');
  let statics = null;
  const skipped = [], dynamicJson = [];
  doc.objects.forEach((o, i) => {
    check(o && typeof o === 'object', `objects[${i}] must be a JSON object`);
    if (o.kind === 'dynamic') {
      dynamicJson.push([o, i]);
    } else if (o.kind !== 'static') {
      // a kind from a later format minor: listed, not drawn (readers skip kinds they do not know)
      skipped.push(`${o.name ?? i} (${o.kind})`);
    } else {
      check(statics === null, 'more than one static object');
      statics = o;
    }
  });
  check(statics !== null, 'no static object');
  const transform = vec(statics.transform, 16, 'static.transform');
  check(transform.every((v, i) => Math.abs(v - (i % 5 === 0 ? 1 : 0)) < 1e-6),
        'this viewer draws static objects in world space only (transform must be identity)');
  const { levels, bands } = levelsOf(statics, bin, views, box, 'static');
  const brickSize = levels[0].brickSize;
  check(levels.every((lv) => lv.brickSize === brickSize), 'this viewer needs the same brick size at every level');
  // every dynamic object is validated (a bad one refuses the file, as the Python reader does); the
  // shader holds MAX_DYNAMIC of them and MAX_SLOTS levels in all (static level k reads canonical
  // level min(k, count - 1), so an object needs at most as many levels as the static object has)
  const dynamic = [];
  let slots = levels.length;
  for (const [o, i] of dynamicJson) {
    const obj = dynamicObject(o, bin, views, `objects[${i}]`);
    check(obj.levels.every((lv) => lv.brickSize === brickSize),
          `objects[${i}]: this viewer needs the static object's brick size (${brickSize}) at every level`);
    obj.levels = obj.levels.slice(0, levels.length);
    if (dynamic.length < MAX_DYNAMIC && slots + obj.levels.length <= MAX_SLOTS) {
      dynamic.push(obj);
      slots += obj.levels.length;
    } else {
      skipped.push(`${obj.name} (dynamic: this viewer draws ${MAX_DYNAMIC} objects and ${MAX_SLOTS} levels in all)`);
    }
  }
  check(!(dynamicJson.length && levels.some((lv) => lv.viewCodes !== null)),
        'view-dependent color and dynamic objects in one asset: not supported (re-bake)');
  for (const [name, sides] of Object.entries(textureSides(levels, dynamic))) {
    check(sides.every((n) => n <= MAX_TEXTURE_3D),
          `the ${name} would be a ${sides.join('x')} texture; this viewer draws at most ${MAX_TEXTURE_3D} texels a side`);
  }
  return { box, background, levels, bands, dynamic, skipped };
}

// The sides of the 3D textures renderer.js stacks grids into, by the rules it stacks them: each
// level's grid along z (x and y: the largest), the static levels then each drawn object's levels.
function textureSides(levels, dynamic) {
  const stack = (grids) => [Math.max(...grids.map((g) => g[0])), Math.max(...grids.map((g) => g[1])),
                            grids.reduce((s, g) => s + g[2], 0)];
  const B = levels[0].brickSize;
  const sides = {
    'stacked indirection grid': stack([...levels, ...dynamic.flatMap((o) => o.levels)].map((lv) => lv.bricks)),
    'stacked skip grid': stack(levels.map((lv, k) => lv.bricks.map((b) => (b * B) / Math.max(B >> k, 1)))),
  };
  if (dynamic.length) {
    sides['displacement grids'] = stack(dynamic.map(({ deformation: d }) => [d.dims[2], d.dims[1], d.keyframes * d.dims[0]]));
  }
  return sides;
}
