"""Byte-level helpers for tests of the .vitrina format: chunk data, re-packing a file around an edited
JSON, re-sealing checksums after an edit in place, and a deterministic stream of mutated files."""
import json
import struct
import zlib

from vitrina.asset import ALIGN, MAGIC, VERSION


def chunk_data(data: bytes) -> tuple[bytes, bytes]:
    """The JSON and BIN chunks' data of a well-formed file."""
    json_len = struct.unpack_from("<I", data, 12)[0]
    bin_len = struct.unpack_from("<I", data, 20 + json_len)[0]
    return data[20:20 + json_len], data[28 + json_len:28 + json_len + bin_len]


def pack(text: bytes, binary: bytes, version: int = VERSION) -> bytes:
    """A file of these chunk data (``text`` already padded), with the CRC chunk from version 2 on."""
    crc = struct.pack("<I4sII", 8, b"CRC\x00", zlib.crc32(text), zlib.crc32(binary)) if version > 1 else b""
    return b"".join([struct.pack("<4sII", MAGIC, version, 28 + len(text) + len(binary) + len(crc)),
                     struct.pack("<I4s", len(text), b"JSON"), text, struct.pack("<I4s", len(binary), b"BIN\x00"),
                     binary, crc])


def repack(doc: dict, data: bytes, version: int = VERSION) -> bytes:
    """A file with the JSON chunk replaced (lengths, alignment and checksums fixed), to reach the deeper checks."""
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * ((-(28 + len(text))) % ALIGN)
    return pack(text, chunk_data(data)[1], version)


def reseal(mutated: bytes, clean: bytes) -> bytes:
    """``mutated`` (``clean`` with bytes changed in place) with its CRC chunk recomputed, so that the
    reader's checks behind the checksums see the change."""
    text, binary = chunk_data(clean)
    crcs = struct.pack("<II", zlib.crc32(mutated[20:20 + len(text)]),
                       zlib.crc32(mutated[28 + len(text):28 + len(text) + len(binary)]))
    return mutated[:-8] + crcs


def mutations(rng, data: bytes, doc: dict, cases: int):
    """``cases`` (kind, bytes) mutations of the file ``data`` (whose JSON is ``doc``; box (-1, 1)^3), a fixed
    mix of single-byte flips (as stored, and with the checksums recomputed), truncations, length-field edits,
    and JSON edits that declare huge dims, brick counts, views and deformation grids."""
    text, binary = chunk_data(data)
    length_fields = {"total": 8, "json length": 12, "bin length": 20 + len(text),
                     "crc length": 28 + len(text) + len(binary)}
    huge = [2 ** 12, 2 ** 16, 2 ** 31 - 1, 2 ** 32, 2 ** 40, 2 ** 63, -1, 0]

    def level_edit(d):
        lv = d["objects"][0]["levels"][int(rng.integers(0, len(d["objects"][0]["levels"])))]
        choice = int(rng.integers(0, 6))
        if choice == 0:  # a 4096^3 level, consistent in itself, with the file's few bricks
            b = int(rng.choice([1, 8, 64]))
            lv.update(dims=[4096] * 3, bricks=[4096 // b] * 3, brick_size=b, voxel_size=2.0 / 4096, origin=[-1.0] * 3)
        elif choice == 1:
            lv.update(brick_count=int(rng.choice(huge)))
        elif choice == 2:
            lv.update(dims=[int(rng.choice(huge))] * 3)
        elif choice == 3:
            lv.update(brick_size=64, bricks=[-(-n // 64) for n in lv["dims"]], brick_count=int(rng.integers(1, 10 ** 6)))
        elif choice == 4:
            d["views"][int(rng.integers(0, len(d["views"])))].update(length=int(rng.choice(huge)))
        else:
            d["views"][int(rng.integers(0, len(d["views"])))].update(offset=int(rng.choice(huge)))

    def deformation_edit(d):
        dynamic = [o for o in d["objects"] if o["kind"] == "dynamic"]
        if not dynamic:
            return level_edit(d)
        deform = dynamic[0]["deformation"]
        choice = int(rng.integers(0, 3))
        if choice == 0:
            deform.update(keyframes=256, dims=[256] * 3)  # 12 GiB of displacement codes
        elif choice == 1:
            deform.update(region_dims=[int(rng.choice([256, 2 ** 20, -5]))] * 3)
        else:
            deform.update(keyframes=int(rng.choice(huge)))

    for case in range(cases):
        kind = case % 6
        if kind in (0, 1):
            buf = bytearray(data)
            buf[int(rng.integers(0, len(buf)))] ^= 1 << int(rng.integers(0, 8))
            yield ("flip", bytes(buf)) if kind == 0 else ("flip, resealed", reseal(bytes(buf), data))
        elif kind == 2:
            yield "truncation", data[:int(rng.integers(0, len(data)))]
        elif kind == 3:
            name = list(length_fields)[int(rng.integers(0, len(length_fields)))]
            buf = bytearray(data)
            old = struct.unpack_from("<I", buf, length_fields[name])[0]
            new = int(rng.choice([0, 1, old - 1, old + 1, old + 16, old - 16, 2 ** 32 - 1, len(data)])) % 2 ** 32
            struct.pack_into("<I", buf, length_fields[name], new if new != old else old ^ 4)
            yield f"{name} edit", bytes(buf)
        else:
            edited = json.loads(json.dumps(doc))
            (level_edit if kind == 4 else deformation_edit)(edited)
            yield "json size edit", repack(edited, data)
