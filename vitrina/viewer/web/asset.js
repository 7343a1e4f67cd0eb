// Reading a .vitrina file (docs/asset-format.md) into typed-array views, with the checks that keep
// every index the shader computes inside its texture. Mirrors vitrina/asset.py's parse_asset.

const MAGIC = 0x4e525456; // "VTRN" read as a little-endian uint32
const VERSION = 1;
const CHUNK_JSON = 0x4e4f534a; // "JSON"
const CHUNK_BIN = 0x004e4942; // "BIN\0"
const ALIGN = 16;
const MAX_DIM = 4096;
export const MAX_LEVELS = 8;

export class AssetError extends Error {}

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
  check(length === count * Type.BYTES_PER_ELEMENT,
        `${where}: view ${index} holds ${length} bytes, its shape needs ${count * Type.BYTES_PER_ELEMENT}`);
  return new Type(bin.buffer, bin.byteOffset + offset, count);
}

function level(d, bin, views, box, where) {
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
          `${where} does not cover the scene box`);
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
  return {
    voxelSize, origin, dims, brickSize, bricks, brickCount, indirection,
    rgb: view(bin, views, d.rgb, Uint16Array, voxels, `${where}.rgb`),
    density: view(bin, views, d.density, Uint8Array, voxels, `${where}.density`),
    rgbBits, rgbMin, rgbMax, gamma, densityMin, densityMax,
  };
}

// ArrayBuffer -> {box, background, levels (fine to coarse), bands, skipped (names of objects of
// kinds this viewer does not draw yet)}; throws AssetError with one line naming the problem.
export function parseAsset(buffer) {
  const bytes = new Uint8Array(buffer);
  const dv = new DataView(buffer);
  check(bytes.length >= 12 && dv.getUint32(0, true) === MAGIC, "not a vitrina asset (no 'VTRN' magic at the start)");
  const version = dv.getUint32(4, true);
  check(version === VERSION, `asset format version ${version}; this viewer reads version ${VERSION} only (re-bake the run, or update vitrina)`);
  check(dv.getUint32(8, true) === bytes.length,
        `the header says ${dv.getUint32(8, true)} bytes but the file has ${bytes.length} (truncated or damaged)`);
  let pos = 12;
  const chunks = [];
  for (const [type, name] of [[CHUNK_JSON, 'JSON'], [CHUNK_BIN, 'BIN']]) {
    check(pos + 8 <= bytes.length, `the file ends before the ${name} chunk`);
    const length = dv.getUint32(pos, true);
    check(dv.getUint32(pos + 4, true) === type, `the chunk at byte ${pos} is not ${name}`);
    pos += 8;
    check(length <= bytes.length - pos, `the ${name} chunk runs past the end of the file`);
    chunks.push(bytes.subarray(pos, pos + length));
    pos += length;
  }
  check(pos === bytes.length, 'stray bytes after the BIN chunk');
  const [jsonBytes, bin] = chunks;
  check(bin.byteOffset % ALIGN === 0, 'the BIN chunk is not 16-byte aligned');
  let doc;
  try {
    doc = JSON.parse(new TextDecoder('utf-8', { fatal: true }).decode(jsonBytes));
  } catch (e) {
    throw new AssetError(`the JSON chunk is not valid UTF-8 JSON (${e.message})`);
  }
  check(doc && doc.asset && doc.asset.format === 'vitrina' && doc.asset.version === VERSION,
        `the JSON's asset.format/version are not 'vitrina'/${VERSION}`);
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
  const skipped = [];
  doc.objects.forEach((o, i) => {
    check(o && typeof o === 'object', `objects[${i}] must be a JSON object`);
    if (o.kind !== 'static') {
      // a kind this viewer does not know yet (issue 8's "dynamic"): listed, not drawn
      skipped.push(`${o.name ?? i} (${o.kind})`);
      return;
    }
    check(statics === null, 'more than one static object');
    statics = o;
  });
  check(statics !== null, 'no static object');
  const transform = vec(statics.transform, 16, 'static.transform');
  check(transform.every((v, i) => Math.abs(v - (i % 5 === 0 ? 1 : 0)) < 1e-6),
        'this viewer draws static objects in world space only (transform must be identity)');
  check(Array.isArray(statics.levels) && statics.levels.length >= 1 && statics.levels.length <= MAX_LEVELS,
        `the static object needs 1 to ${MAX_LEVELS} levels`);
  const levels = statics.levels.map((d, k) => level(d, bin, views, box, `levels[${k}]`));
  levels.forEach((lv, k) => {
    check(Math.abs(lv.voxelSize / (levels[0].voxelSize * 2 ** k) - 1) < 1e-5, `levels[${k}].voxel_size must be 2^${k} times level 0's`);
    check(lv.brickSize === levels[0].brickSize, 'this viewer needs the same brick size at every level');
  });
  check(Array.isArray(statics.lod_bands) && statics.lod_bands.length === levels.length - 1,
        `lod_bands must hold ${levels.length - 1} [start, end] pairs`);
  const bands = statics.lod_bands.map((b, k) => vec(b, 2, `lod_bands[${k}]`));
  const edges = bands.flat();
  check(edges.every((e, i) => e >= 0 && (i === 0 || e >= edges[i - 1])), 'lod_bands must be increasing');
  return { box, background, levels, bands, skipped };
}
