"""The .vitrina format: exact byte round trip, layout rules, checksums, and a reader that refuses damaged
files with one line (fuzzers feed it hundreds of mutated files: no crash, no hang, no large allocation)."""
import json
import os
import struct
import subprocess
import sys
import time
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest

from _asset_files import chunk_data, mutations, pack, repack, reseal
from vitrina.asset import ALIGN, MAGIC, Asset, Deformation, DynamicObject, QuantizedLevel, \
    StaticObject, asset_bytes, parse_asset, read_asset, write_asset
from vitrina.cameras import Cameras, look_at
from vitrina.errors import VitrinaError
from vitrina.player import PlayerScene, RenderConfig

BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


def random_level(rng, k: int, resolution: int = 32, brick: int = 8, fill: float = 0.3) -> QuantizedLevel:
    vs = 2.0 / resolution * 2 ** k
    dims = (resolution >> k,) * 3
    bricks = tuple(-(-d // brick) for d in dims)
    used = rng.random(bricks) < fill
    ind = np.full(bricks, -1, np.int32)
    ind[used] = np.arange(used.sum())
    n = int(used.sum())
    rgb = rng.integers(0, 2 ** 16, (n, brick, brick, brick), dtype=np.uint16)
    density = rng.integers(0, 256, (n, brick, brick, brick), dtype=np.uint8)
    return QuantizedLevel(vs, BOX[0], dims, brick, ind, rgb, density, (5, 6, 5), (0.1, 0.0, 0.2), (0.9, 1.0, 0.8),
                          0.8, 0.0, 40.0 + k)


def random_asset(seed: int = 0) -> Asset:
    rng = np.random.default_rng(seed)
    levels = [random_level(rng, k) for k in range(3)]
    static = StaticObject(levels, [(1.8, 2.2), (4.8, 5.2)])
    return Asset(BOX, (1.0, 1.0, 1.0), static, {"fov_deg": 110.0}, {"note": "test"})


def test_bytes_round_trip_is_exact(tmp_path):
    asset = random_asset()
    path = write_asset(tmp_path / "a.vitrina", asset)
    back = read_asset(path)
    assert path.read_bytes() == asset_bytes(back)  # read -> write gives the same bytes
    assert back.box == BOX and back.background == (1.0, 1.0, 1.0) and back.bake == {"note": "test"}
    assert back.static.lod_bands == [(1.8, 2.2), (4.8, 5.2)]
    for a, b in zip(asset.static.levels, back.static.levels):
        assert np.array_equal(a.indirection, b.indirection) and np.array_equal(a.rgb, b.rgb)
        assert np.array_equal(a.density, b.density)
        assert (a.voxel_size, a.dims, a.rgb_bits, a.rgb_min, a.density_max) == \
               (b.voxel_size, b.dims, b.rgb_bits, b.rgb_min, b.density_max)
    assert not list(tmp_path.glob(".*tmp*"))  # the temporary file was renamed away


def glossy_asset(seed: int = 0) -> Asset:
    """:func:`random_asset` with view-dependent color on every level."""
    rng = np.random.default_rng(seed)
    asset = random_asset(seed)
    for level in asset.static.levels:
        level.view = rng.integers(0, 256, level.rgb.shape + (9,), dtype=np.uint8)
        level.view_min, level.view_max = tuple(-3.0 + 0.1 * j for j in range(9)), tuple(2.0 + 0.1 * j for j in range(9))
    return asset


def test_view_dependent_color_round_trips_and_old_fields_stay_put(tmp_path):
    asset = glossy_asset()
    data = asset_bytes(asset)
    back = parse_asset(data)
    assert asset_bytes(back) == data
    for a, b in zip(asset.static.levels, back.static.levels):
        assert np.array_equal(a.view, b.view) and a.view_min == b.view_min and a.view_max == b.view_max
        assert b.nbytes == a.indirection.nbytes + a.rgb.nbytes + a.density.nbytes + a.view.nbytes
    # without view-dependent color the bytes are those of a file written before it existed: no new keys
    assert b'"view"' not in asset_bytes(random_asset()) and b'"view_min"' not in asset_bytes(random_asset())
    # and the player decodes the coefficients as the format says: min + q / 255 * (max - min)
    scene = PlayerScene.from_asset(back)
    level = asset.static.levels[0]
    expected = np.asarray(level.view_min) + level.view[0].reshape(-1, 9) / 255.0 * (
        np.asarray(level.view_max) - np.asarray(level.view_min))
    np.testing.assert_allclose(scene.pool[:512, 4:], expected, rtol=1e-6, atol=1e-6)  # rgba, then 9


def test_layout_header_chunks_and_alignment():
    data = asset_bytes(random_asset())
    magic, version, total = struct.unpack_from("<4sII", data, 0)
    assert (magic, version, total) == (MAGIC, 2, len(data))
    json_len, kind = struct.unpack_from("<I4s", data, 12)
    assert kind == b"JSON"
    doc = json.loads(data[20:20 + json_len])
    bin_len, kind = struct.unpack_from("<I4s", data, 20 + json_len)
    bin_start = 28 + json_len
    assert kind == b"BIN\x00" and bin_start % ALIGN == 0
    # the CRC chunk closes the file: CRC-32 of the JSON chunk's data, then of the BIN chunk's
    crc_len, kind, crc_json, crc_bin = struct.unpack_from("<I4sII", data, bin_start + bin_len)
    assert (crc_len, kind) == (8, b"CRC\x00") and bin_start + bin_len + 16 == len(data)
    assert crc_json == zlib.crc32(data[20:20 + json_len]) and crc_bin == zlib.crc32(data[bin_start:bin_start + bin_len])
    level = doc["objects"][0]["levels"][0]
    view = doc["views"][level["indirection"]]
    assert view["offset"] % ALIGN == 0
    ind = np.frombuffer(data, "<i4", count=view["length"] // 4, offset=bin_start + view["offset"])
    assert np.array_equal(ind.reshape(level["bricks"]), random_asset().static.levels[0].indirection)


def one_line_error(data: bytes) -> str:
    with pytest.raises(VitrinaError) as info:
        parse_asset(data, "x.vitrina")
    message = str(info.value)
    assert "\n" not in message and message.startswith("x.vitrina: ")
    return message


def test_reader_refuses_bad_magic_version_and_truncation(tmp_path):
    data = asset_bytes(random_asset())
    assert "magic" in one_line_error(b"GLTF" + data[4:])
    newer = data[:4] + struct.pack("<I", 3) + data[8:]
    assert "version 3" in one_line_error(newer)
    assert "truncated" in one_line_error(data[:-100])
    assert "magic" in one_line_error(b"")
    with pytest.raises(VitrinaError, match="no asset at"):
        read_asset(tmp_path / "missing.vitrina")
    fifo = tmp_path / "fifo.vitrina"
    os.mkfifo(fifo)
    # refused before opening: a FIFO's open blocks, a device never ends
    for not_a_file, words in ((tmp_path, "is a folder"), (Path("/dev/zero"), "not a regular file"),
                              (fifo, "not a regular file")):
        with pytest.raises(VitrinaError, match=words):
            read_asset(not_a_file)


def test_checksums_catch_bit_rot_and_version_1_still_reads():
    data = asset_bytes(random_asset())
    text, binary = chunk_data(data)
    for offset, chunk in ((28 + len(text) + len(binary) // 2, "BIN"), (20 + len(text) // 2, "JSON"),
                          (len(data) - 1, "BIN"), (len(data) - 5, "JSON")):
        rotten = bytearray(data)
        rotten[offset] ^= 0x10  # one bit: values, structure and lengths all still plausible
        message = one_line_error(bytes(rotten))
        assert f"{chunk} chunk checksum mismatch" in message and "bake it again" in message, message
    # a version 1 file (no CRC chunk) reads as before, to the same asset
    old = pack(text, binary, version=1)
    assert asset_bytes(parse_asset(old)) == data
    # a version 2 file whose header says 1 has a CRC chunk no version 1 file has: refused, not misread
    downgraded = data[:4] + struct.pack("<I", 1) + data[8:]
    assert "stray bytes" in one_line_error(downgraded)
    # and the version 2 layout demands its CRC chunk
    assert "ends before the CRC chunk" in one_line_error(pack(text, binary, version=1)[:4] + struct.pack("<I", 2) +
                                                          old[8:])


def test_reader_checks_offsets_ranges_and_consistency():
    data = asset_bytes(random_asset())
    doc = json.loads(data[20:20 + struct.unpack_from("<I", data, 12)[0]])
    level = doc["objects"][0]["levels"][0]
    cases = [
        (lambda d: d["views"][0].update(offset=8), "multiple of 16"),
        (lambda d: d["views"][1].update(length=10 ** 9), "outside"),
        (lambda d: level.update(brick_count=level["brick_count"] + 1), "bytes"),
        (lambda d: level.update(dims=[32, 32, 5000]), "outside"),
        (lambda d: level.update(voxel_size=1e-3), "does not cover"),
        (lambda d: level.update(rgb_bits=[8, 8, 8]), "16 bits"),
        (lambda d: level.update(density_min=50.0), "minimum exceeds"),
        (lambda d: level.update(brick_size=6), "power of two"),
        (lambda d: d["objects"][0].update(lod_bands=[[2.2, 1.8], [4.8, 5.2]]), "increasing"),
        (lambda d: d["scene"].update(box=[[0, 0, 0], [0, 1, 1]]), "min < max"),
        (lambda d: d["objects"][0].update(kind="particles"), "no static object"),
    ]
    for mutate, expected in cases:
        mutated = json.loads(json.dumps(doc))
        level = mutated["objects"][0]["levels"][0]
        mutate(mutated)
        assert expected in one_line_error(repack(mutated, data)), expected
    clean = repack(doc, data)
    nan = reseal(clean.replace(b'"density_gamma":0.8', b'"density_gamma":NaN', 1), clean)
    assert "NaN" in one_line_error(nan)
    # an indirection entry pointing past the pool: caught before the player could read out of bounds
    bad = bytearray(data)
    view = doc["views"][doc["objects"][0]["levels"][0]["indirection"]]
    struct.pack_into("<i", bad, 28 + struct.unpack_from("<I", data, 12)[0] + view["offset"], 10 ** 6)
    assert "points outside" in one_line_error(reseal(bytes(bad), data))


def test_reader_checks_the_view_dependent_color():
    data = asset_bytes(glossy_asset())
    doc = json.loads(data[20:20 + struct.unpack_from("<I", data, 12)[0]])
    cases = [
        (lambda lv: lv.update(view_min=lv["view_max"][:-1] + [99.0]), "view_min exceeds"),
        (lambda lv: lv.update(view_max=[1e9] * 9), "outside"),
        (lambda lv: lv.update(view_min=[0.0] * 8), "list of 9"),
        (lambda lv: lv.update(view=lv["rgb"]), "bytes"),
        (lambda lv: lv.pop("view_max"), "lacks 'view_max'"),
    ]
    for mutate, expected in cases:
        mutated = json.loads(json.dumps(doc))
        mutate(mutated["objects"][0]["levels"][0])
        assert expected in one_line_error(repack(mutated, data)), expected
    # a moving object beside view-dependent color: the viewers do not draw that pair
    asset = glossy_asset()
    still = Deformation(BOX, np.zeros((1, 2, 2, 2, 3), np.uint8), (0.0,) * 3, (0.0,) * 3, BOX, np.ones((1, 1, 1), np.uint8))
    asset.dynamic = [DynamicObject([random_level(np.random.default_rng(1), 0)], [], BOX, still)]
    assert "view-dependent color and dynamic objects" in one_line_error(asset_bytes(asset))
    asset.static = random_asset().static
    assert len(parse_asset(asset_bytes(asset)).dynamic) == 1  # the same file without view-dependent color


def test_unknown_objects_are_skipped_not_refused():
    data = asset_bytes(random_asset())
    doc = json.loads(data[20:20 + struct.unpack_from("<I", data, 12)[0]])
    doc["objects"].append({"name": "smoke", "kind": "particles", "time_range": [0, 1]})
    asset = parse_asset(repack(doc, data))
    assert asset.skipped_objects == ["smoke (particles)"]


def test_fuzzed_files_never_crash_or_hang():
    """300 mutations (byte flips, truncations, splices, JSON value edits; checksums recomputed, so that
    the checks behind them see the change): each file is refused with one VitrinaError line, or it
    loads and the player renders it."""
    rng = np.random.default_rng(7)
    asset = random_asset()
    asset.static.levels = asset.static.levels[:2]
    asset.static.lod_bands = asset.static.lod_bands[:1]
    data = asset_bytes(asset)
    json_len = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + json_len])
    camera = Cameras(look_at(np.array([2.5, 1.0, 1.5]), np.zeros(3))[None], 12.0, 12.0, 6.0, 6.0, 12, 12)
    weird = [0, -1, 1, 2 ** 31, -2 ** 40, 1e308, -1e-308, 0.5, "8", None, [], {}, True, [1, 2, 3]]
    outcomes = {"refused": 0, "rendered": 0}
    PlayerScene.from_asset(parse_asset(data, "clean.vitrina")).render(camera, 0, RenderConfig())  # compile first
    slowest = 0.0
    for trial in range(300):
        start = time.perf_counter()
        kind = trial % 4
        if kind == 0:  # flip a few bytes anywhere
            buf = bytearray(data)
            for pos in rng.integers(0, len(buf), rng.integers(1, 9)):
                buf[pos] = rng.integers(0, 256)
            mutated = reseal(bytes(buf), data)
        elif kind == 1:  # truncate or extend
            cut = int(rng.integers(0, len(data)))
            mutated = data[:cut] if trial % 8 == 1 else data + bytes(int(rng.integers(1, 64)))
        elif kind == 2:  # bytes inside the JSON chunk (structure, numbers, keys)
            buf = bytearray(data)
            for pos in rng.integers(20, 20 + json_len, rng.integers(1, 4)):
                buf[pos] = int(rng.choice(list(b'0123456789-.e[]{}",:')))
            mutated = reseal(bytes(buf), data)
        else:  # one JSON value replaced by a weird one, lengths kept valid
            mutated_doc = json.loads(json.dumps(doc))
            node, path = mutated_doc, []
            while isinstance(node, (dict, list)) and node:
                key = (rng.choice(list(node)) if isinstance(node, dict) else int(rng.integers(0, len(node))))
                path.append((node, key))
                node = node[key]
            parent, key = path[-1]
            parent[key] = weird[int(rng.integers(0, len(weird)))]
            mutated = repack(mutated_doc, data)
        try:
            loaded = parse_asset(mutated, "fuzz.vitrina")
        except VitrinaError as exc:
            assert "\n" not in str(exc)
            outcomes["refused"] += 1
            continue
        try:
            scene = PlayerScene.from_asset(loaded)
        except VitrinaError:
            outcomes["refused"] += 1
            continue
        out = scene.render(camera, 0, RenderConfig())
        assert out["rgb"].shape == (12, 12, 3)
        outcomes["rendered"] += 1
        slowest = max(slowest, time.perf_counter() - start)
    # a 12x12 render of a 2-level asset takes milliseconds: seconds would mean a runaway march
    assert slowest < 5.0, f"the reader or player hangs on some input ({slowest:.1f} s for one file)"
    assert outcomes["refused"] > 100 and outcomes["rendered"] > 20, outcomes


def sparse_giant(brick: int = 64) -> Asset:
    """One 4096^3 level (the format's largest) over BOX that stores 2 bricks: legitimately sparse."""
    bricks = (4096 // brick,) * 3
    ind = np.full(bricks, -1, np.int32)
    ind[0, 0, 0], ind[-1, -1, -1] = 0, 1
    rgb = np.full((2, brick, brick, brick), 0x7BEF, np.uint16)
    density = np.full((2, brick, brick, brick), 200, np.uint8)
    level = QuantizedLevel(2.0 / 4096, BOX[0], (4096,) * 3, brick, ind, rgb, density)
    return Asset(BOX, (1.0, 1.0, 1.0), StaticObject([level], []))


def test_declared_sizes_are_bounded_by_the_file_before_any_array_exists():
    data = asset_bytes(sparse_giant())  # 2.5 MiB: a 1 MiB indirection grid, 2 bricks of 64^3
    tracemalloc.start()
    try:
        asset = parse_asset(data)  # views into data: read without copying a declared size
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, peak
    assert asset.static.levels[0].dims == (4096,) * 3 and asset.static.levels[0].brick_count == 2
    # the same file declaring bricks of 8: a 512^3 int32 grid (512 MiB) cannot be in 2.5 MiB
    doc = json.loads(chunk_data(data)[0])
    doc["objects"][0]["levels"][0].update(brick_size=8, bricks=[512] * 3)
    message = one_line_error(repack(doc, data))
    assert "needs 512.0 MiB, more than the file's whole BIN data (2.5 MiB)" in message, message


def test_hundreds_of_mutated_assets_fail_in_one_line_without_large_allocations():
    """240 mutations of a glossy asset (view-dependent buffers) and of one with a dynamic object: each
    reads or raises one VitrinaError line, never anything else, in bounded time and memory."""
    rng = np.random.default_rng(28)
    dynamic = random_asset(1)
    still = Deformation(BOX, np.zeros((2, 3, 3, 3, 3), np.uint8), (0.0,) * 3, (0.1,) * 3, BOX,
                        np.ones((2, 2, 2), np.uint8))
    dynamic.dynamic = [DynamicObject([random_level(rng, 0, 16)], [], BOX, still)]
    outcomes, peak, slowest = {}, 0, 0.0
    tracemalloc.start()
    try:
        for base in (glossy_asset(3), dynamic):
            data = asset_bytes(base)
            doc = json.loads(chunk_data(data)[0])
            for kind, mutated in mutations(rng, data, doc, 120):
                tracemalloc.reset_peak()
                before = tracemalloc.get_traced_memory()[0]
                start = time.perf_counter()
                try:
                    parse_asset(mutated, "fuzz.vitrina")
                    result = "read"
                except VitrinaError as exc:
                    assert "\n" not in str(exc) and str(exc).startswith("fuzz.vitrina: "), str(exc)
                    result = "refused"
                slowest = max(slowest, time.perf_counter() - start)
                peak = max(peak, tracemalloc.get_traced_memory()[1] - before)
                outcomes[kind, result] = outcomes.get((kind, result), 0) + 1
    finally:
        tracemalloc.stop()
    assert sum(outcomes.values()) == 240
    # as stored, every damage is caught: by the checksums, or by the layout checks before them
    for kind in ("flip", "truncation", "total edit", "json length edit", "bin length edit", "crc length edit"):
        assert outcomes.get((kind, "read"), 0) == 0, (kind, outcomes)
    assert outcomes.get(("json size edit", "refused"), 0) >= 70, outcomes
    assert peak < 4 << 20, f"a mutated file made the reader allocate {peak / 2 ** 20:.1f} MiB"
    assert slowest < 1.0, f"{slowest:.2f} s for one file"


def test_damaged_assets_through_the_cli_end_in_one_line(tmp_path):
    data = asset_bytes(random_asset())
    text, binary = chunk_data(data)
    doc = json.loads(text)
    doc["objects"][0]["levels"][0].update(dims=[4096] * 3, bricks=[512] * 3, voxel_size=2.0 / 4096)
    rotten = bytearray(data)
    rotten[28 + len(text) + 100] ^= 0x01
    files = {"rotten": bytes(rotten), "truncated": data[:len(data) // 3], "huge": repack(doc, data),
             "json length": data[:12] + struct.pack("<I", 2 ** 31) + data[16:]}
    for name, content in files.items():
        (tmp_path / f"{name}.vitrina").write_bytes(content)
    commands = [[sys.executable, "-m", "vitrina", "view", str(tmp_path / f"{name}.vitrina"), "--no-open", "--port", "0"]
                for name in files]
    commands += [[sys.executable, "-m", "vitrina", "render", str(tmp_path / "rotten.vitrina"), "--orbit", "1",
                  "--size", "8x8", "-o", str(tmp_path / "out")],
                 [sys.executable, "-m", "vitrina", "view", "/dev/zero", "--no-open", "--port", "0"]]
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in commands]
    expected = ["checksum mismatch", "truncated", "needs 512.0 MiB", "past the end", "checksum mismatch",
                "not a regular file"]
    for proc, words in zip(procs, expected):
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 1 and "Traceback" not in err, err
        assert len(err.strip().splitlines()) == 1 and words in err, err
    assert not (tmp_path / "out").exists()
