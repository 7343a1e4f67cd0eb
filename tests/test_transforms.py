"""transforms.json family: nerfstudio / instant-ngp reading, and the scene/ writer's round trip."""
import filecmp
import json

import numpy as np
import pytest

from vitrina import datasets
from vitrina.errors import VitrinaError
from vitrina.datasets import DatasetError


def assert_same_cameras(a, b):
    for name in ("c2w", "fx", "fy", "cx", "cy", "distortion"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-6, rtol=0, err_msg=name)
    np.testing.assert_array_equal(a.width, b.width)
    np.testing.assert_array_equal(a.height, b.height)


def tree_files(root):
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def round_trip(scene, tmp_path):
    """load -> write -> load -> write: the two reads agree, the two writes are byte-identical."""
    first = datasets.write_scene(scene, tmp_path / "first")
    again = datasets.load(first)
    second = datasets.write_scene(again, tmp_path / "second")
    files = tree_files(first)
    assert files == tree_files(second)
    mismatched = filecmp.cmpfiles(first, second, [str(f) for f in files], shallow=False)[1]
    assert not mismatched, mismatched
    assert again.format == "vitrina" and again.metadata["source_format"] == scene.format
    assert_same_cameras(scene.cameras, again.cameras)
    assert {k: v.tolist() for k, v in scene.splits.items()} == {k: v.tolist() for k, v in again.splits.items()}
    np.testing.assert_allclose(scene.scene_box, again.scene_box, atol=1e-12)
    np.testing.assert_array_equal(scene.background, again.background)
    if scene.times is None:
        assert again.times is None
    else:
        np.testing.assert_allclose(scene.times, again.times, atol=1e-12)
    if scene.points is not None:
        np.testing.assert_array_equal(scene.points, again.points)
        np.testing.assert_array_equal(scene.point_colors, again.point_colors)
    for i in range(len(scene)):
        tolerance = 0 if scene.images is None else 0.5 / 255  # in-memory float images become 8-bit PNGs
        np.testing.assert_allclose(scene.load_rgba(i), again.load_rgba(i), atol=tolerance, rtol=0)
        if scene.has_masks:
            np.testing.assert_array_equal(scene.load_mask(i), again.load_mask(i))
        if scene.has_depth and scene.load_depth(i) is not None:
            np.testing.assert_allclose(scene.load_depth(i), again.load_depth(i), atol=0.5e-3 + 1e-6, rtol=0)
    if scene.image_paths is not None:  # image files are copied byte for byte
        for src, dst in zip(scene.image_paths, again.image_paths):
            assert filecmp.cmp(src, dst, shallow=False)
    return again


def test_round_trip_blender_with_depth(data_dir, tmp_path):
    lego = datasets.load(data_dir / "blender_lego_400")
    scene = lego.subset(np.r_[lego.splits["train"][:4], lego.splits["test"][:3]])
    again = round_trip(scene, tmp_path)
    assert again.has_depth and again.load_depth(0) is None and again.load_depth(4).max() > 2.0
    assert [p.name for p in again.image_paths[:2]] == ["train_r_0.png", "train_r_1.png"]  # stems repeat


def test_round_trip_dnerf_masks_and_times(data_dir, tmp_path):
    scene = datasets.load(data_dir / "dnerf_collision")
    scene = scene.subset(np.r_[0:3, 108:110, 129:131])
    again = round_trip(scene, tmp_path)
    assert again.mask_classes[3] == "sphere_3"


def test_round_trip_neus_masks(data_dir, tmp_path):
    scene = datasets.load(data_dir / "dtu_scan65_800").subset([0, 10, 20])
    round_trip(scene, tmp_path)


def test_round_trip_llff_points(data_dir, tmp_path):
    round_trip(datasets.load(data_dir / "llff_fern").subset(range(0, 20, 4)), tmp_path)


def test_round_trip_in_memory_images(data_dir, tmp_path):
    scene = datasets.load(data_dir / "dnerf_lego_tiny")
    round_trip(scene.subset(np.r_[0:4, 50:52, 61:63]), tmp_path)


def test_write_refuses_existing_output_unless_overwrite(data_dir, tmp_path):
    scene = datasets.load(data_dir / "dnerf_lego_tiny").subset([0, 1])
    out = tmp_path / "scene"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(VitrinaError, match="--overwrite"):
        datasets.write_scene(scene, out)
    with pytest.raises(VitrinaError, match="not a folder vitrina wrote"):  # a user's folder, --overwrite or not
        datasets.write_scene(scene, out, overwrite=True)
    assert (out / "keep.txt").read_text() == "mine"
    (out / "keep.txt").unlink()
    datasets.write_scene(scene, out)  # empty: written
    datasets.write_scene(scene.subset([0]), out, overwrite=True)  # vitrina's own scene: replaced
    assert len(datasets.load(out)) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["scene"]  # no temporary folders left behind


def test_instant_ngp_variant(data_dir, tmp_path):
    """instant-ngp style: camera_angle_x, no w/h (read from the images), paths with suffix, aabb_scale."""
    src = data_dir / "blender_lego_400"
    meta = json.loads((src / "transforms_train.json").read_text())
    frames = [{"file_path": str(src / (f["file_path"][2:] + ".png")), "transform_matrix": f["transform_matrix"]}
              for f in meta["frames"][:5]]
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"camera_angle_x": meta["camera_angle_x"], "aabb_scale": 4, "frames": frames}))
    scene = datasets.load(tmp_path)
    blender = datasets.load(src)
    assert scene.format == "instant-ngp" and scene.metadata["aabb_scale"] == 4
    assert_same_cameras(scene.cameras, blender.cameras[:5])


def test_nerfstudio_per_frame_intrinsics_distortion_and_splits(data_dir, tmp_path):
    src = data_dir / "llff_fern" / "images_8"
    names = sorted(p.name for p in src.iterdir())[:4]
    (tmp_path / "images").symlink_to(src)
    frames = [{"file_path": f"images/{n}", "transform_matrix": np.eye(4).tolist()} for n in names]
    frames[1] |= {"fl_x": 300.0, "fl_y": 310.0, "k1": -0.1}
    (tmp_path / "transforms.json").write_text(json.dumps({
        "camera_model": "OPENCV", "fl_x": 400.0, "fl_y": 401.0, "cx": 250.0, "cy": 190.0, "w": 504, "h": 378,
        "k1": 0.02, "p2": 0.001, "frames": frames, "test_filenames": [f"images/{names[3]}"]}))
    scene = datasets.load(tmp_path)
    assert scene.format == "nerfstudio"
    assert scene.cameras.fx.tolist() == [400.0, 300.0, 400.0, 400.0]
    assert scene.cameras.fy[1] == 310.0 and scene.cameras.cx[1] == 250.0
    assert scene.cameras.distortion[:, 0].tolist() == [0.02, -0.1, 0.02, 0.02]
    assert scene.cameras.distortion[0, 5] == 0.001
    assert scene.splits["test"].tolist() == [3]


def test_fisheye_and_missing_focal_are_clear_errors(tmp_path):
    (tmp_path / "a.png").write_bytes(b"")
    frame = {"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}
    (tmp_path / "transforms.json").write_text(json.dumps({"w": 4, "h": 4, "frames": [frame]}))
    with pytest.raises(DatasetError, match="no focal length"):
        datasets.load(tmp_path)
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"w": 4, "h": 4, "fl_x": 2, "camera_model": "OPENCV_FISHEYE", "frames": [frame]}))
    with pytest.raises(DatasetError, match="OPENCV_FISHEYE"):
        datasets.load(tmp_path)
