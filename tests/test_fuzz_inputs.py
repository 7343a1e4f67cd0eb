"""Malformed datasets and photo folders: each ends in one error line and a non-zero exit, never a
traceback or a signal, and the user's file beside the output is left as it was."""
import json
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from vitrina.cli import main
from vitrina.datasets import DatasetError, Scene, write_scene
from vitrina.synth import SynthConfig, render_dynamic, render_static

SENTINEL_TEXT = "my notes, not vitrina's\n"


# ---- builders ----------------------------------------------------------------------------------------
def png_header(width: int, height: int) -> bytes:
    """A PNG that declares ``width x height`` in its IHDR and holds no pixels: it opens, never decodes."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)) + chunk(b"IEND", b"")


@pytest.fixture(scope="session")
def base_scene(tmp_path_factory) -> Path:
    """A 6-view nerfstudio dataset at 40x30 with label maps, depth and points (vitrina's scene/ layout)."""
    scene = render_static(SynthConfig(width=40, height=30, n_views=6, n_test=0, n_points=300))
    return write_scene(scene, tmp_path_factory.mktemp("fuzz") / "base")


@pytest.fixture(scope="session")
def base_clip(tmp_path_factory) -> Path:
    """A 12-frame dynamic clip at 32x24 with per-frame times and label maps."""
    clip = render_dynamic(SynthConfig(width=32, height=24, n_points=200), n_frames=12)
    return write_scene(clip, tmp_path_factory.mktemp("fuzz") / "clip")


@pytest.fixture
def workspace(tmp_path) -> Path:
    """``tmp/`` with the user's ``notes.txt``: every case writes its output beside it."""
    (tmp_path / "notes.txt").write_text(SENTINEL_TEXT)
    return tmp_path


def copy_dataset(base: Path, workspace: Path) -> Path:
    return Path(shutil.copytree(base, workspace / "data"))


def edit_json(data: Path, edit) -> None:
    path = data / "transforms.json"
    meta = json.loads(path.read_text())
    result = edit(meta)
    path.write_text(json.dumps(meta if result is None else result))


def set_frame(k: int, key: str, value):
    def edit(meta):
        meta["frames"][k][key] = value
    return edit


def set_pose(k: int, change):
    def edit(meta):
        matrix = np.array(meta["frames"][k]["transform_matrix"])
        meta["frames"][k]["transform_matrix"] = change(matrix).tolist()
    return edit


def with_column(matrix, j, value):
    matrix = matrix.copy()
    matrix[:3, j] = value
    return matrix


def scaled_rotation(matrix, factor):
    matrix = matrix.copy()
    matrix[:3, :3] *= factor
    return matrix


def sheared(matrix):
    matrix = matrix.copy()
    matrix[:3, 0] += 0.3 * matrix[:3, 1]
    return matrix


def assert_one_line_failure(rc: int, out: str, err: str, workspace: Path, *expected: str) -> str:
    """A non-zero exit, one error line (progress lines are indented), no traceback, notes.txt untouched."""
    assert rc != 0
    assert "Traceback" not in out + err
    errors = [line for line in err.splitlines() if line and not line.startswith(" ")]
    assert len(errors) == 1, err
    assert errors[0].startswith("vitrina ") and ": error: " in errors[0], errors[0]
    for text in expected:
        assert text in errors[0], errors[0]
    assert (workspace / "notes.txt").read_text() == SENTINEL_TEXT
    return errors[0]


def run_main(argv, capsys, workspace, *expected) -> str:
    rc = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return assert_one_line_failure(rc, captured.out, captured.err, workspace, *expected)


# ---- transforms.json: poses, intrinsics, sizes, JSON types ------------------------------------------
JSON_CASES = {  # name -> (edit of the parsed transforms.json, a piece of the expected error line)
    "pose NaN": (set_pose(2, lambda m: np.where(np.eye(4) == 1, m, np.nan)), "frame 2"),
    "pose Inf": (set_pose(2, lambda m: m + np.array([[0, 0, 0, np.inf]] + [[0] * 4] * 3)), "not a finite number"),
    "pose all zeros": (set_pose(2, np.zeros_like), "all zeros"),
    "pose singular": (set_pose(3, lambda m: with_column(m, 1, 0.0)), "singular"),
    "pose scaled": (set_pose(1, lambda m: scaled_rotation(m, 2.0)), "not orthonormal"),
    "pose slightly scaled": (set_pose(1, lambda m: scaled_rotation(m, 1.01)), "not orthonormal"),
    "pose sheared": (set_pose(4, sheared), "not orthonormal"),
    "pose reflected": (set_pose(0, lambda m: with_column(m, 0, -m[:3, 0])), "reflection"),
    "pose last row": (set_pose(0, lambda m: np.vstack([m[:3], [0, 0, 1, 1]])), "last row"),
    "pose far away": (set_pose(5, lambda m: np.hstack([m[:, :3], [[1e9], [0], [0], [1]]])), "beyond"),
    "pose 3x3": (set_frame(2, "transform_matrix", np.eye(3).tolist()), "4 rows of 4"),
    "pose a string": (set_frame(2, "transform_matrix", "identity"), "4 rows of 4"),
    "pose entry a string": (set_frame(2, "transform_matrix", [[1, 0, 0, "x"]] + np.eye(4)[1:].tolist()),
                            "not a finite number"),
    "pose missing": (lambda meta: meta["frames"][2].pop("transform_matrix") and None, "no transform_matrix"),
    "focal zero": (set_frame(1, "fl_x", 0.0), "not positive"),
    "focal negative": (set_frame(1, "fl_y", -30.0), "not positive"),
    "focal a string": (set_frame(1, "fl_x", "long"), "not a finite number"),
    "focal NaN": (set_frame(1, "fl_x", float("nan")), "not a finite number"),
    "cx null": (set_frame(1, "cx", None), "cx is null"),
    "distortion NaN": (set_frame(1, "k1", float("inf")), "k1"),
    "fisheye k4": (set_frame(1, "k4", 0.1), "fisheye"),
    "zero field of view": (lambda meta: [f.pop("fl_x") and f.pop("fl_y") and f.update(camera_angle_x=0.0)
                                         for f in meta["frames"]] and None, "not a field of view"),
    "tiny field of view": (lambda meta: [f.pop("fl_x") and f.pop("fl_y") and f.update(camera_angle_x=1e-308)
                                         for f in meta["frames"]] and None, "not all finite"),
    "width a word": (set_frame(0, "w", "wide"), "not a finite number"),
    "width zero": (set_frame(0, "w", 0), "not a positive whole number"),
    "width fractional": (set_frame(0, "w", 40.5), "not a positive whole number"),
    "width wrong": (set_frame(3, "w", 80), "its image is 40x30 but the dataset declares 80x30"),
    "size above the limit": (lambda meta: meta["frames"][3].update(w=20000, h=20000), "MP limit"),
    "root a list": (lambda meta: [meta], "JSON root is a list"),
    "root a number": (lambda meta: 7, "JSON root is a number"),
    "frames an object": (lambda meta: meta.update(frames={"a": 1}), "expected a list of frames"),
    "frames empty": (lambda meta: meta.update(frames=[]), "has no frames"),
    "frame a number": (lambda meta: meta["frames"].__setitem__(1, 5), "frame 1 is a number"),
    "file_path missing": (lambda meta: meta["frames"][1].pop("file_path") and None, "frame 1 has no file_path"),
    "file_path a number": (set_frame(1, "file_path", 12), "not a file path"),
    "file_path with a NUL": (set_frame(1, "file_path", "images/a\u0000b.png"), "not a usable file path"),
    "image missing": (set_frame(4, "file_path", "images/gone.png"), "image not found"),
    "vitrina block a list": (lambda meta: meta.update(vitrina=[1, 2]), "expected an object"),
    "scene box a word": (lambda meta: meta["vitrina"].update(scene_box="big"), "scene box"),
    "scene box empty": (lambda meta: meta["vitrina"].update(scene_box=[[1, 1, 1], [0, 0, 0]]), "scene box"),
    "background short": (lambda meta: meta["vitrina"].update(background=[1, 1]), "background"),
    "label names bad": (lambda meta: meta["vitrina"].update(semantic_classes={"x": 3}), "label id"),
    "time a word": (lambda meta: [f.update(time="noon") for f in meta["frames"]] and None, "time"),
    "time on some frames": (set_frame(0, "time", 0.5), "some frames have a 'time'"),
    "depth scale negative": (lambda meta: meta["vitrina"].update(depth_scale=-1), "depth scale"),
    "label map missing": (set_frame(2, "semantic_path", "masks/gone.png"), "label map not found"),
    "train_filenames a word": (lambda meta: meta.update(train_filenames="all"), "train_filenames"),
}


@pytest.mark.parametrize("name", sorted(JSON_CASES))
def test_malformed_transforms_json_is_one_line(name, base_scene, workspace, capsys):
    edit, expected = JSON_CASES[name]
    data = copy_dataset(base_scene, workspace)
    edit_json(data, edit)
    run_main(["info", data], capsys, workspace, expected)


@pytest.mark.parametrize("name", ["pose Inf", "pose all zeros", "pose NaN", "pose singular", "width wrong"])
def test_train_refuses_bad_poses_before_any_work(name, base_scene, workspace, capsys):
    edit, expected = JSON_CASES[name]
    data = copy_dataset(base_scene, workspace)
    edit_json(data, edit)
    for extra in ([], ["--no-ndc"]):
        run_main(["train", data, "-o", workspace / "run", "--max-steps", 2, *extra], capsys, workspace, expected)
        assert not (workspace / "run").exists()  # refused at load, before the run folder


def write_bytes_case(name: str, data: Path) -> None:
    """Damage one file of the dataset in place."""
    image = data / "images" / "frame_00002.png"
    if name == "non-UTF-8 JSON":
        path = data / "transforms.json"
        path.write_bytes(path.read_bytes().replace(b"OPENCV", b"OP\xe9NCV"))
    elif name == "invalid JSON":
        path = data / "transforms.json"
        path.write_bytes(path.read_bytes()[:-40])
    elif name == "deep JSON":
        (data / "transforms.json").write_text("[" * 100_000 + "]" * 100_000)
    elif name == "zero-byte image":
        image.write_bytes(b"")
    elif name == "text as image":
        image.write_text("this is not a picture")
    elif name == "huge declared image":
        image.write_bytes(png_header(14000, 14000))
    elif name == "image of another size":
        Image.new("RGB", (20, 15)).save(image)
    elif name == "label map of another size":
        Image.new("L", (80, 60)).save(data / "masks" / "frame_00002.png")
    elif name == "depth map of another size":
        Image.new("I;16", (41, 30)).save(data / "depth" / "frame_00002.png")
    elif name == "damaged point cloud":
        (data / "sparse_pc.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n")


BYTE_CASES = {
    "non-UTF-8 JSON": "not UTF-8",
    "invalid JSON": "not valid JSON",
    "deep JSON": "nested too deeply",
    "zero-byte image": "empty file",
    "text as image": "cannot read image",
    "huge declared image": "is 14000x14000 = 196 MP, above the 100 MP limit (set VITRINA_MAX_PIXELS to raise it)",
    "image of another size": "its image is 20x15 but the dataset declares 40x30",
    "label map of another size": "its label map is 80x60 but its image is 40x30",
    "depth map of another size": "its depth map is 41x30",
    "damaged point cloud": "point cloud",
}


@pytest.mark.parametrize("name", sorted(BYTE_CASES))
def test_damaged_files_are_one_line(name, base_scene, workspace, capsys):
    data = copy_dataset(base_scene, workspace)
    write_bytes_case(name, data)
    run_main(["info", data], capsys, workspace, BYTE_CASES[name])


def test_pixel_limit_is_configurable(base_scene, workspace, capsys, monkeypatch):
    data = copy_dataset(base_scene, workspace)
    monkeypatch.setenv("VITRINA_MAX_PIXELS", "1000")
    run_main(["info", data], capsys, workspace, "40x30 is above the 0.001 MP limit")
    monkeypatch.setenv("VITRINA_MAX_PIXELS", "1200")
    assert main(["info", str(data), "--json"]) == 0
    monkeypatch.setenv("VITRINA_MAX_PIXELS", "lots")
    run_main(["info", data], capsys, workspace, "VITRINA_MAX_PIXELS=lots")


def test_truncated_image_is_refused_by_train(base_scene, workspace, capsys):
    """The header is intact (info passes), the pixels are not: train stops at the ray bank in one line."""
    data = copy_dataset(base_scene, workspace)
    image = data / "images" / "frame_00002.png"
    image.write_bytes(image.read_bytes()[:200])
    assert main(["info", str(data)]) == 0
    capsys.readouterr()
    run_main(["train", data, "-o", workspace / "run", "--max-steps", 2], capsys, workspace,
             "cannot read image", "frame_00002.png")


def test_info_strict_fails_on_warnings_only(base_scene, workspace, capsys):
    data = copy_dataset(base_scene, workspace)
    assert main(["info", str(data), "--strict"]) == 0  # a clean dataset
    capsys.readouterr()
    edit_json(data, set_frame(1, "cx", 400.0))  # the principal point outside the image: a warning
    assert main(["info", str(data), "--json"]) == 0
    assert "principal point" in json.loads(capsys.readouterr().out)["warnings"][0]
    run_main(["info", data, "--strict"], capsys, workspace, "--strict: 1 warning", "frame 1")


# ---- the other readers: D-NeRF npz, LLFF, NeuS ----------------------------------------------------------
def write_npz(folder: Path, **overrides) -> Path:
    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 2, 3] = 4.0
    arrays = {"images": rng.random((4, 8, 8, 3), dtype=np.float32), "poses": poses,
              "times": np.linspace(0, 1, 4), "focal": np.array(10.0)} | overrides
    folder.mkdir(exist_ok=True)
    np.savez(folder / "clip.npz", **arrays)
    return folder / "clip.npz"


def nan_at(array, index):
    array = array.copy()
    array[index] = np.nan
    return array


NPZ_CASES = {
    "images 3-D": ({"images": np.zeros((4, 8, 8))}, "expected 4 dimensions"),
    "images of strings": ({"images": np.full((4, 8, 8, 3), "x")}, "not numbers"),
    "poses 3x4": ({"poses": np.zeros((4, 3, 4))}, "do not match"),
    "poses short": ({"poses": np.tile(np.eye(4), (3, 1, 1))}, "do not match"),
    "poses NaN": ({"poses": nan_at(np.tile(np.eye(4), (4, 1, 1)), (1, 0, 3))}, "frame 1"),
    "focal two numbers": ({"focal": np.array([10.0, 11.0])}, "one number"),
    "focal zero": ({"focal": np.array(0.0)}, "not positive"),
    "images NaN": ({"images": nan_at(np.zeros((4, 8, 8, 3), np.float32), (2, 1, 1, 0))}, "NaN or Inf pixel"),
    "times NaN": ({"times": np.array([0, np.nan, 0.5, 1])}, "its time is nan"),
}


@pytest.mark.parametrize("name", sorted(NPZ_CASES))
def test_malformed_dnerf_npz_is_one_line(name, workspace, capsys):
    overrides, expected = NPZ_CASES[name]
    npz = write_npz(workspace / "data", **overrides)
    run_main(["info", npz], capsys, workspace, expected)


def test_truncated_npz_is_one_line(workspace, capsys):
    npz = write_npz(workspace / "data")
    npz.write_bytes(npz.read_bytes()[:300])
    run_main(["info", npz], capsys, workspace)


def write_llff(folder: Path, poses_bounds) -> Path:
    (folder / "images").mkdir(parents=True)
    for k in range(2):
        Image.new("RGB", (40, 30), (k * 90, 50, 50)).save(folder / "images" / f"im{k}.png")
    np.save(folder / "poses_bounds.npy", poses_bounds, allow_pickle=True)
    return folder


def llff_poses(n=2) -> np.ndarray:
    down_right_back = np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]])  # LLFF's axes of an upright camera
    pose = np.concatenate([down_right_back, [[0], [0], [0]], [[30], [40], [35]]], 1)
    return np.concatenate([np.tile(pose.reshape(-1), (n, 1)), np.tile([1.0, 10.0], (n, 1))], 1)


LLFF_CASES = {
    "shape N x 15": (llff_poses()[:, :15], "(N, 17)"),
    "no rows": (np.zeros((0, 17)), "(N, 17)"),
    "pickled objects": (np.array([{"a": 1}], dtype=object), "cannot read"),
    "zero focal": (llff_poses() * np.r_[np.ones(14), 0, 1, 1], "must be positive"),
    "pose NaN": (np.where(np.arange(17) == 3, np.nan, llff_poses()), "NaN or Inf"),
    "three poses for two images": (llff_poses(3), "has 2 images but poses_bounds.npy has 3 poses"),
}


@pytest.mark.parametrize("name", sorted(LLFF_CASES))
def test_malformed_llff_is_one_line(name, workspace, capsys):
    poses_bounds, expected = LLFF_CASES[name]
    data = write_llff(workspace / "data", poses_bounds)
    run_main(["info", data], capsys, workspace, expected)


def test_llff_poses_bounds_of_text_is_one_line(workspace, capsys):
    data = write_llff(workspace / "data", llff_poses())
    (data / "poses_bounds.npy").write_text("1 2 3\n")
    run_main(["info", data], capsys, workspace, "cannot read")


def write_neus(folder: Path, world_mat) -> Path:
    (folder / "image").mkdir(parents=True)
    for k in range(2):
        Image.new("RGB", (40, 30), (50, k * 90, 50)).save(folder / "image" / f"{k:03d}.png")
    np.savez(folder / "cameras_sphere.npz", world_mat_0=world_mat, world_mat_1=world_mat)
    return folder


def neus_projection() -> np.ndarray:
    K = np.array([[35.0, 0, 20], [0, 35, 15], [0, 0, 1]])
    P = np.eye(4)
    P[:3, :4] = K @ np.hstack([np.eye(3), [[0], [0], [4]]])
    return P


@pytest.mark.parametrize("world_mat,expected", [
    (np.zeros((4, 4)), "invertible"),
    (np.eye(3), "expected 4x4"),
    (np.where(np.eye(4) == 1, np.inf, neus_projection()), "invertible"),
])
def test_malformed_neus_is_one_line(world_mat, expected, workspace, capsys):
    data = write_neus(workspace / "data", world_mat)
    run_main(["info", data], capsys, workspace, expected)


def test_good_tiny_readers_still_load(workspace, capsys):
    """The builders above make valid datasets: the cases fail by their one change alone."""
    assert main(["info", str(write_npz(workspace / "npz"))]) == 0
    assert main(["info", str(write_llff(workspace / "llff", llff_poses()))]) == 0
    assert main(["info", str(write_neus(workspace / "neus", neus_projection()))]) == 0


# ---- dynamic label maps -------------------------------------------------------------------------------
def test_dynamic_label_maps_of_another_size_are_refused(base_clip, workspace, capsys):
    data = copy_dataset(base_clip, workspace)
    for path in sorted((data / "masks").glob("*.png")):
        labels = np.asarray(Image.open(path))
        Image.fromarray(labels.repeat(2, 0).repeat(2, 1)).save(path)
    run_main(["train", data, "-o", workspace / "run", "--dynamic", "--max-steps", 2], capsys, workspace,
             "frame 0 (frame_00000): its label map is 64x48 but its image is 32x24")


def test_empty_dynamic_region_names_the_way_out():
    from vitrina.errors import VitrinaError
    from vitrina.train.dynamic import DynamicTrainConfig, choose_region

    clip = render_dynamic(SynthConfig(width=32, height=24, n_points=200), n_frames=12)
    clip.masks = np.zeros_like(clip.masks)
    clip.masks[0] = 2  # the product everywhere in one frame, nowhere in the others: no hull
    box = torch.tensor(clip.scene_box, dtype=torch.float32)
    with pytest.raises(VitrinaError, match="dynamic region from the label maps is empty.*--dynamic-box"):
        choose_region(clip, np.arange(12), box, DynamicTrainConfig())
    region = choose_region(render_dynamic(SynthConfig(width=32, height=24, n_points=200), n_frames=12),
                           np.arange(12), box, DynamicTrainConfig())
    assert 0 < region.mask.fraction < 1  # the clip's own label maps give a region


# ---- the ray bank: the last guard before the kernels ---------------------------------------------------
def test_ray_bank_refuses_non_finite_rays_and_pixels():
    from vitrina.train.rays import build_ray_bank

    scene = render_static(SynthConfig(width=24, height=18, n_views=3, n_test=0, n_points=50))
    assert len(build_ray_bank(scene, [0, 1, 2])) == 3 * 24 * 18
    wild = Scene(cameras=scene.cameras.scaled(1.0), images=scene.images)
    wild.cameras.distortion[1, 0] = 1e6  # finite, but undistorting diverges: NaN directions
    with pytest.raises(DatasetError, match=r"frame 1 \(frame_00001\): its rays have NaN or Inf"), \
            np.errstate(over="ignore", invalid="ignore"):
        build_ray_bank(wild, [0, 1, 2])
    images = scene.images.copy()
    images[2, 5, 5, 1] = np.nan
    with pytest.raises(DatasetError, match=r"frame 2 \(frame_00002\): its image has NaN"):
        build_ray_bank(Scene(cameras=scene.cameras, images=images), [0, 1, 2])


def test_scene_refuses_bad_cameras_in_memory():
    scene = render_static(SynthConfig(width=24, height=18, n_views=3, n_test=0, n_points=50))
    c2w = scene.cameras.c2w.copy()
    c2w[1, 0, 3] = np.inf
    cams = scene.cameras.scaled(1.0)
    cams.c2w = c2w
    with pytest.raises(DatasetError, match="frame 1 .*NaN or Inf"):
        Scene(cameras=cams, images=scene.images)


# ---- photo folders for vitrina process -------------------------------------------------------------------
def good_photo(path: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    Image.fromarray((rng.random((48, 64, 3)) * 255).astype(np.uint8)).save(path)


def photo_folder(name: str, folder: Path) -> None:
    folder.mkdir()
    if name == "one photo":
        good_photo(folder / "a.jpg", 0)
    elif name == "non-images":
        (folder / "readme.txt").write_text("hello")
        (folder / "data.bin").write_bytes(bytes(range(256)))
    elif name == "zero-byte":
        (folder / "a.jpg").write_bytes(b"")
        (folder / "b.png").write_bytes(b"")
    elif name == "truncated JPEG":
        good_photo(folder / "a.jpg", 1)
        (folder / "a.jpg").write_bytes((folder / "a.jpg").read_bytes()[:400])
    elif name == "text named .jpg":
        (folder / "a.jpg").write_text("not a photo at all")
    elif name == "huge declared PNG":
        (folder / "big.png").write_bytes(png_header(14000, 14000))
    elif name == "three photos and a huge PNG":
        for k in range(3):
            good_photo(folder / f"p{k}.jpg", k)
        (folder / "big.png").write_bytes(png_header(14000, 14000))


PHOTO_CASES = {
    "empty": "no readable JPG/PNG photos",
    "one photo": "only 1 usable images",
    "non-images": "no readable JPG/PNG photos",
    "zero-byte": "no readable JPG/PNG photos",
    "truncated JPEG": "no readable JPG/PNG photos",
    "text named .jpg": "no readable JPG/PNG photos",
    "huge declared PNG": "no readable JPG/PNG photos",
    "three photos and a huge PNG": "only 3 usable images",
}


@pytest.mark.parametrize("name", sorted(PHOTO_CASES))
def test_malformed_photo_folders_are_one_line(name, workspace, capsys):
    photo_folder(name, workspace / "photos")
    rc = main(["process", str(workspace / "photos"), "-o", str(workspace / "scene")])
    captured = capsys.readouterr()
    assert_one_line_failure(rc, captured.out, captured.err, workspace, PHOTO_CASES[name])
    if "huge" in name:  # the photo is named with its size and the limit
        assert "big.png is 14000x14000 = 196 MP, above the 100 MP limit" in captured.err
    assert not (workspace / "scene").exists()


# ---- real processes: exit codes, no tracebacks, no signals ------------------------------------------------
def run_vitrina(*args, cwd: Path):
    return subprocess.run([sys.executable, "-m", "vitrina", *map(str, args)], capture_output=True, text=True,
                          timeout=300, cwd=cwd)


@pytest.mark.parametrize("name", ["pose Inf", "pose all zeros"])
def test_train_on_a_bad_pose_exits_1_not_a_signal(name, base_scene, workspace):
    """Before: SIGSEGV (exit 139) inside the backward for these."""
    edit, expected = JSON_CASES[name]
    data = copy_dataset(base_scene, workspace)
    edit_json(data, edit)
    result = run_vitrina("train", data, "-o", workspace / "run", "--max-steps", 2, "--no-ndc", cwd=workspace)
    assert result.returncode == 1
    assert_one_line_failure(result.returncode, result.stdout, result.stderr, workspace, expected)


def test_subprocess_cases_exit_1(base_scene, workspace):
    data = copy_dataset(base_scene, workspace)
    write_bytes_case("non-UTF-8 JSON", data)
    result = run_vitrina("info", data, "--strict", cwd=workspace)
    assert result.returncode == 1
    assert_one_line_failure(result.returncode, result.stdout, result.stderr, workspace, "not UTF-8")
    photo_folder("huge declared PNG", workspace / "photos")
    result = run_vitrina("process", workspace / "photos", "-o", workspace / "scene", cwd=workspace)
    assert result.returncode == 1
    assert_one_line_failure(result.returncode, result.stdout, result.stderr, workspace, "no readable")
