"""Each reader on its real dataset: counts per split, a known intrinsic, and geometry that holds."""
import json

import numpy as np
import pytest

from vitrina import datasets
from vitrina.cameras import Cameras, focal_from_fov
from vitrina.datasets import PRODUCT, DatasetError


def inside(cams, i, uv, depth):
    return (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cams.width[i]) & (uv[:, 1] >= 0) & (uv[:, 1] < cams.height[i])


def triangulate(cams, idx, uvs):
    """Least-squares point nearest to the rays through ``uvs`` of cameras ``idx``; max reprojection error."""
    a, b = np.zeros((3, 3)), np.zeros(3)
    for i, uv in zip(idx, uvs):
        o, d = cams.pixel_rays(i, uv[None])
        d = d[0] / np.linalg.norm(d[0])
        proj = np.eye(3) - np.outer(d, d)
        a, b = a + proj, b + proj @ o[0]
    x = np.linalg.solve(a, b)
    return x, max(np.linalg.norm(cams.project(x[None], i)[0][0] - uv) for i, uv in zip(idx, uvs))


# ---- Blender (NeRF-synthetic) -------------------------------------------------------------------

@pytest.fixture(scope="module")
def lego(data_dir):
    return datasets.load(data_dir / "blender_lego_400")


def test_blender_counts_and_intrinsics(lego, data_dir):
    assert lego.format == "blender"
    assert {k: len(v) for k, v in lego.splits.items()} == {"train": 100, "test": 200}
    assert "val" in lego.metadata["warnings"][0]  # transforms_val.json lists images this copy lacks
    fov = json.loads((data_dir / "blender_lego_400/transforms_train.json").read_text())["camera_angle_x"]
    assert lego.cameras.fx[0] == pytest.approx(0.5 * 400 / np.tan(0.5 * fov))
    assert lego.cameras.width[0] == 400 and lego.cameras.cx[0] == 200
    img = lego.load_image(0)
    assert img.shape == (400, 400, 3) and img[0, 0].tolist() == [1.0, 1.0, 1.0]  # white background


def test_blender_depth_backprojects_onto_matching_colors(lego):
    test = lego.splits["test"]
    errors, baselines = [], []
    for a, b in [(0, 3), (40, 43), (120, 124)]:
        i, j = test[a], test[b]
        depth = lego.load_depth(i)
        fg = depth > 0
        origins, dirs = lego.cameras.image_rays(i)
        points = origins[fg] + depth[fg][:, None] * dirs[fg]
        uv, z = lego.cameras.project(points, j)
        ok = inside(lego.cameras, j, uv, z)
        px = np.floor(uv[ok]).astype(int)
        depth_j = lego.load_depth(j)[px[:, 1], px[:, 0]]
        visible = np.abs(depth_j - z[ok]) < 0.05  # not occluded in view j
        assert visible.mean() > 0.6
        assert np.median(np.abs(depth_j - z[ok])[visible]) < 0.02  # 8-bit depth steps are 0.031 units
        colors_i = lego.load_image(i)[fg][ok][visible]
        colors_j = lego.load_image(j)[px[visible, 1], px[visible, 0]]
        errors.append(np.median(np.abs(colors_i - colors_j)))
        baselines.append(np.median(np.abs(colors_i - np.random.default_rng(0).permutation(colors_j))))
    assert max(errors) < 0.03, errors
    assert max(errors) < 0.3 * min(baselines), (errors, baselines)


# ---- D-NeRF (JSON and npz) ------------------------------------------------------------------------

def test_dnerf_json_counts_times_and_per_frame_focal(data_dir):
    scene = datasets.load(data_dir / "dnerf_collision")
    assert scene.format == "dnerf"
    assert {k: len(v) for k, v in scene.splits.items()} == {"train": 108, "val": 21, "test": 21}
    assert sorted(np.unique(scene.cameras.fx.round(2))) == [768.39, 857.8, 965.69]
    train_times = scene.times[scene.splits["train"]]
    assert train_times[0] == 0.0 and train_times.max() <= 1.0 and np.all(np.diff(train_times) > 0)
    assert scene.mask_classes == {0: "background", 1: "sphere_1", 2: "sphere_2", 3: "sphere_3"}
    mask = scene.load_mask(0)
    assert mask.shape == (800, 800) and set(np.unique(mask)) <= {0, 1, 2, 3}


def test_dnerf_json_per_frame_focal_triangulates_the_spheres(data_dir):
    """Sphere centres seen by 4 consecutive frames (different cameras, ~the same time) triangulate
    consistently only with the per-frame focal lengths; camera_angle_x alone doubles the error."""
    scene = datasets.load(data_dir / "dnerf_collision")
    fov = json.loads((data_dir / "dnerf_collision/transforms_train.json").read_text())["camera_angle_x"]
    c = scene.cameras
    f = focal_from_fov(fov, 800)
    naive = Cameras(c.c2w, f, f, c.cx, c.cy, c.width, c.height)
    order = np.argsort(scene.times)
    masks = [scene.load_mask(i) for i in range(len(scene))]
    good, bad = [], []
    for start in range(0, len(order) - 4, 4):
        window = order[start:start + 4]
        for label in (1, 2, 3):
            idx, uvs = [], []
            for i in window:
                rows, cols = np.nonzero(masks[i] == label)
                if len(rows) >= 100:
                    idx.append(i)
                    uvs.append(np.array([cols.mean() + 0.5, rows.mean() + 0.5]))
            if len(idx) >= 3 and len(np.unique(c.fx[idx])) > 1:
                good.append(triangulate(c, idx, uvs)[1])
                bad.append(triangulate(naive, idx, uvs)[1])
    assert len(good) > 50
    assert np.median(good) < 7.0, np.median(good)  # pixels, in 800x800 images
    assert np.median(bad) > 1.5 * np.median(good)


def test_dnerf_npz_splits_focal_and_object_at_origin(data_dir):
    scene = datasets.load(data_dir / "dnerf_lego_tiny")
    assert scene.format == "dnerf-npz"
    assert {k: len(v) for k, v in scene.splits.items()} == {"train": 50, "val": 11, "test": 20}
    assert scene.cameras.fx[0] == pytest.approx(138.8889, abs=1e-3)
    assert scene.times[scene.splits["val"][0]] == 0.0
    # the lego sits at the world origin: its projection is on the object (not the black background)
    hits = 0
    for i in range(len(scene)):
        uv, z = scene.cameras.project(np.zeros((1, 3)), i)
        col, row = np.floor(uv[0]).astype(int)
        hits += z[0] > 0 and scene.load_image(i)[row, col].sum() > 0.05
    assert hits == len(scene)


# ---- NeuS / IDR (DTU) ---------------------------------------------------------------------------

def test_neus_dtu_intrinsics_rescaled_and_centre_in_mask(data_dir):
    scene = datasets.load(data_dir / "dtu_scan65_800")
    assert scene.format == "neus" and len(scene) == 49
    assert scene.metadata["intrinsics_scale"] == 0.5
    assert (scene.cameras.width[0], scene.cameras.height[0]) == (800, 600)
    # principal point near the centre of the 800x600 images (it would be near 800x600 at full scale)
    assert abs(np.median(scene.cameras.cx) - 400) < 40 and abs(np.median(scene.cameras.cy) - 300) < 40
    for i in range(len(scene)):
        uv, z = scene.cameras.project(np.zeros((1, 3)), i)  # scale_mat puts the object at the origin
        col, row = np.floor(uv[0]).astype(int)
        mask = scene.load_mask(i)
        assert z[0] > 0 and mask[row, col] == PRODUCT, i
    assert set(np.unique(scene.load_mask(0))) == {0, PRODUCT}


def test_neus_mask_is_inside_the_unit_sphere_silhouette(data_dir):
    """Every object pixel's ray passes within the unit sphere (scale_mat's promise)."""
    scene = datasets.load(data_dir / "dtu_scan65_800")
    for i in (0, 20, 40):
        mask = scene.load_mask(i) == PRODUCT
        o, d = scene.cameras.image_rays(i, stride=4)
        m = mask[2::4, 2::4][: o.shape[0], : o.shape[1]]
        o, d = o[m], d[m] / np.linalg.norm(d[m], axis=-1, keepdims=True)
        miss = np.linalg.norm(o - np.sum(o * d, -1, keepdims=True) * d, axis=-1)  # ray-origin distance
        assert np.mean(miss < 1.0) > 0.99


# ---- LLFF ---------------------------------------------------------------------------------------

def test_llff_fern_points_land_in_the_cameras(data_dir):
    scene = datasets.load(data_dir / "llff_fern")
    assert scene.format == "llff" and len(scene) == 20
    assert {k: len(v) for k, v in scene.splits.items()} == {"train": 17, "test": 3}
    assert scene.metadata["factor"] == 8 and scene.cameras.width[0] == 504
    assert scene.cameras.fx[0] == pytest.approx(3260.526 * 504 / 4032, rel=1e-5)
    assert len(scene.points) == 10091
    color_err, shuffled_err = [], []
    rng = np.random.default_rng(0)
    for i in range(len(scene)):
        uv, z = scene.cameras.project(scene.points, i)
        ok = inside(scene.cameras, i, uv, z)
        assert ok.mean() >= 0.9, (i, ok.mean())
        px = np.floor(uv[ok]).astype(int)
        seen = scene.load_image(i)[px[:, 1], px[:, 0]] * 255
        color_err.append(np.median(np.abs(seen - scene.point_colors[ok]).mean(1)))
        shuffled_err.append(np.median(np.abs(seen - rng.permutation(scene.point_colors[ok])).mean(1)))
    assert np.median(color_err) < 0.5 * np.median(shuffled_err), (color_err, shuffled_err)


def test_llff_other_factor_and_missing_folder(data_dir):
    scene = datasets.load(data_dir / "llff_fern", factor=4)
    assert scene.cameras.width[0] == 1008
    with pytest.raises(DatasetError, match="images_2"):
        datasets.load(data_dir / "llff_fern", factor=2)


# ---- detection and errors -----------------------------------------------------------------------

@pytest.mark.parametrize("name,fmt", [("blender_lego_400", "blender"), ("dnerf_deformation", "blender"),
                                      ("dnerf_lego_tiny", "dnerf-npz"), ("dtu_scan65_800", "neus"),
                                      ("llff_fern", "llff")])
def test_detect_format(data_dir, name, fmt):
    assert datasets.detect_format(data_dir / name) == fmt


def test_unknown_and_missing_paths_give_one_line_errors(tmp_path):
    with pytest.raises(DatasetError, match="no known dataset"):
        datasets.load(tmp_path)
    with pytest.raises(DatasetError, match="does not exist"):
        datasets.load(tmp_path / "nope")
    (tmp_path / "transforms.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        datasets.load(tmp_path)


def test_downscaled_scene_averages_pixels_and_scales_cameras(data_dir):
    scene = datasets.load(data_dir / "dtu_scan65_800")
    small = scene.subset([0, 7]).downscaled(2)
    assert (small.cameras.width[0], small.cameras.height[0]) == (400, 300)
    big, half = scene.load_image(7), small.load_image(1)
    blocks = big.reshape(300, 2, 400, 2, 3).mean((1, 3))
    assert np.abs(half - blocks).max() < 1e-5  # box filter = the mean of each 2x2 block
    centre = np.zeros((1, 3))
    assert np.allclose(small.cameras.project(centre, 1)[0], scene.cameras.project(centre, 7)[0] / 2, atol=1e-6)
    assert set(np.unique(small.load_mask(1))) <= {0, 2} and small.frame_names() == ["000000", "000007"]
