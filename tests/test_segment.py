"""vitrina.segment and `vitrina segment`: automatic masks against ground truth (synth labels, DTU masks,
LEGO alpha), user control, dataset masks, safe writing, one-line errors.

Small subsets keep this file under a minute on two cores; the acceptance runs (20 views each) are in
bench/segment.py.
"""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from vitrina import datasets
from vitrina.datasets import BACKGROUND, PRODUCT, STAND, Scene, select_views, write_scene
from vitrina.segment import SegmentConfig, SegmentError, class_ious, dataset_labels, save, segment
from vitrina.cli import main
from vitrina.errors import VitrinaError

AUTOMATIC = SegmentConfig(use_dataset_masks=False)


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "vitrina", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def mean_ious(labels, truth) -> dict[int, float]:
    per_view = [class_ious(p, t) for p, t in zip(labels, truth)]
    return {k: float(np.mean([v[k] for v in per_view])) for k in (BACKGROUND, STAND, PRODUCT)}


@pytest.fixture(scope="module")
def bottle():
    """12 views at 200x150 of the bottle on its plinth, its exact labels kept aside as the truth."""
    from vitrina.synth import SynthConfig, render_static

    scene = render_static(SynthConfig(product="bottle", n_views=12, width=200, height=150))
    return dataclasses.replace(scene, masks=None), list(scene.masks)


@pytest.fixture()
def bottle_scene(bottle, tmp_path):
    """The bottle written as a scene/ without masks (a fresh copy per test)."""
    return write_scene(bottle[0], tmp_path / "scene")


# ---- automatic masks against ground truth ------------------------------------------------------------

@pytest.mark.parametrize("product", ["bottle", "watch"])
def test_synth_three_classes(product, bottle):
    from vitrina.synth import SynthConfig, render_static

    if product == "bottle":
        scene, truth = bottle
    else:
        rendered = render_static(SynthConfig(product=product, n_views=12, width=200, height=150))
        scene, truth = dataclasses.replace(rendered, masks=None), list(rendered.masks)
    seg = segment(scene, AUTOMATIC)
    ious = mean_ious(seg.labels, truth)
    assert np.mean(list(ious.values())) >= 0.90  # measured 0.955 (bottle), 0.948 (watch)
    assert ious[PRODUCT] >= 0.90 and ious[STAND] >= 0.85
    assert seg.sources == ["automatic"] * 12 and seg.report["geometry"]["stand"]


def test_dtu_product_iou_against_its_masks(data_dir):
    ref = datasets.load(data_dir / "dtu_scan65_800")
    scene = ref.subset(np.round(np.linspace(0, len(ref) - 1, 12)).astype(int))  # 800x600, no points: triangulated
    seg = segment(scene, AUTOMATIC)
    ious = mean_ious(seg.labels, [scene.load_mask(i) for i in range(len(scene))])
    assert ious[PRODUCT] >= 0.90  # measured 0.948
    assert seg.report["timings_s"]["total"] < 60
    assert all(m.shape == (600, 800) for m in seg.labels)


def test_lego_from_rgb_alone(data_dir):
    """Blender RGBA composited on white: the alpha never reaches the segmentation (the same masks from
    the files and from an alpha-free RGB copy), yet the product matches it."""
    from vitrina.sfm import triangulate_known_poses

    files = datasets.load(data_dir / "blender_lego_400").split("train").subset(np.arange(0, 100, 10))
    files = triangulate_known_poses(files)  # once, so that both runs see the same points
    rgb = Scene(cameras=files.cameras, images=np.stack([files.load_image(i) for i in range(len(files))]),
                points=files.points, scene_box=files.scene_box)
    assert rgb.images.shape[-1] == 3
    from_files, from_rgb = segment(files, AUTOMATIC), segment(rgb, AUTOMATIC)
    for a, b in zip(from_files.labels, from_rgb.labels):
        np.testing.assert_array_equal(a, b)
    alpha = [np.where(files.load_rgba(i)[..., 3] >= 0.5, PRODUCT, BACKGROUND) for i in range(len(files))]
    assert mean_ious(from_rgb.labels, alpha)[PRODUCT] >= 0.95  # measured 0.991
    assert not from_rgb.report["geometry"]["stand"]  # LEGO's base plate is part of the product


# ---- user control ---------------------------------------------------------------------------------------

def test_user_masks_win_and_guide_the_rest(bottle, tmp_path):
    scene, truth = bottle
    folder = tmp_path / "mine"
    folder.mkdir()
    names = scene.frame_names()
    for i in (0, 4):  # binary 0/255 product masks for two views
        Image.fromarray(np.where(truth[i] == PRODUCT, 255, 0).astype(np.uint8)).save(folder / f"{names[i]}.png")
    seg = segment(scene, AUTOMATIC, user_masks=folder)
    assert seg.sources.count("user") == 2 and seg.report["sources"] == {"user": 2, "dataset": 0, "automatic": 10}
    np.testing.assert_array_equal(seg.labels[0], np.where(truth[0] == PRODUCT, PRODUCT, BACKGROUND))
    assert mean_ious(seg.labels, truth)[PRODUCT] >= 0.90
    # Label maps are read as labels (1 = stand), and a 0/1 folder as binary product masks.
    (folder / f"{names[4]}.png").unlink()
    Image.fromarray(truth[0]).save(folder / f"{names[0]}.png")
    np.testing.assert_array_equal(segment(scene, AUTOMATIC, frames=[0], user_masks=folder).labels[0], truth[0])
    Image.fromarray((truth[0] == PRODUCT).astype(np.uint8)).save(folder / f"{names[0]}.png")
    assert set(np.unique(segment(scene, AUTOMATIC, frames=[0], user_masks=folder).labels[0])) == {0, PRODUCT}


def test_user_mask_errors_are_one_line(bottle, tmp_path):
    scene, truth = bottle
    folder = tmp_path / "mine"
    folder.mkdir()
    Image.fromarray(truth[0]).save(folder / "holiday.png")
    with pytest.raises(SegmentError, match="1 of 1 masks in .* match no image") as info:
        segment(scene, AUTOMATIC, user_masks=folder)
    assert "\n" not in str(info.value)
    (folder / "holiday.png").unlink()
    Image.fromarray(truth[0][:75, :100]).save(folder / f"{scene.frame_names()[3]}.png")
    with pytest.raises(SegmentError, match="is 100x75 but its image frame_00003 is 200x150"):
        segment(scene, AUTOMATIC, user_masks=folder)
    with pytest.raises(SegmentError, match="does not exist"):
        segment(scene, AUTOMATIC, user_masks=tmp_path / "missing")


def test_product_box_replaces_the_found_one(bottle):
    scene, truth = bottle
    seg = segment(scene, dataclasses.replace(AUTOMATIC, product_box=(-0.3, -0.3, -0.42, 0.3, 0.3, 0.5)))
    assert "product box given by the user" in seg.report["geometry"]["notes"]
    assert seg.report["geometry"]["box"]["lo"] == [-0.3, -0.3, -0.42]
    assert mean_ious(seg.labels, truth)[PRODUCT] >= 0.90
    # A box beside the product finds no product there.
    away = segment(scene, dataclasses.replace(AUTOMATIC, product_box=(1.0, 1.0, -0.4, 1.5, 1.5, 0.5)), frames=[0])
    assert mean_ious(away.labels, truth[:1])[PRODUCT] < 0.1
    with pytest.raises(SegmentError, match="x0 < x1"):
        SegmentConfig(product_box=(0, 0, 0, -1, 1, 1))


# ---- dataset masks, views -----------------------------------------------------------------------------

def test_dataset_masks_are_read_as_they_are(data_dir, tmp_path):
    assert main(["segment", str(data_dir / "dtu_scan65_800"), "-o", str(tmp_path / "dtu"), "--views", "0:49:12"]) == 0
    out, ref = datasets.load(tmp_path / "dtu"), datasets.load(data_dir / "dtu_scan65_800")
    assert len(out) == 5 and out.mask_classes == {0: "background", 1: "stand", 2: "product"}
    for k, i in enumerate(range(0, 49, 12)):
        np.testing.assert_array_equal(out.load_mask(k), ref.load_mask(i))  # binary mask -> 2 / 0
    meta = json.loads((tmp_path / "dtu" / "transforms.json").read_text())
    assert meta["vitrina"]["metadata"]["segment"]["sources"] == {"user": 0, "dataset": 5, "automatic": 0}
    dnerf = datasets.load(data_dir / "dnerf_deformation")  # sphere and cube ids -> product
    raw, labels = dnerf.load_mask(0), dataset_labels(dnerf, 0)
    np.testing.assert_array_equal(labels, np.where(raw > 0, PRODUCT, BACKGROUND))
    lego = datasets.load(data_dir / "blender_lego_400")  # Blender alpha is its product mask
    assert set(np.unique(dataset_labels(lego, 0))) == {BACKGROUND, PRODUCT}


def test_select_views(data_dir):
    lego = datasets.load(data_dir / "blender_lego_400")
    assert select_views(lego, None).tolist() == list(range(300))
    assert select_views(lego, "train[::5]").tolist() == list(range(0, 100, 5))
    assert select_views(lego, "test[0:2]").tolist() == [100, 101]
    assert select_views(lego, "0:9:4").tolist() == [0, 4, 8] and select_views(lego, "7,3").tolist() == [7, 3]
    for bad, reason in (("val", "no split 'val'"), ("1,300", "from 0 to 299"), ("a:b", "give all")):
        with pytest.raises(datasets.DatasetError, match=reason):
            select_views(lego, bad)


# ---- writing: in place, atomic, never over a user's file ---------------------------------------------

def test_in_place_writes_referenced_masks_and_keeps_user_files(bottle, bottle_scene):
    _, truth = bottle
    assert main(["segment", str(bottle_scene), "--views", "0:6"]) == 0
    scene = datasets.load(bottle_scene)
    assert scene.format == "vitrina" and scene.mask_classes == {0: "background", 1: "stand", 2: "product"}
    masks = [scene.load_mask(i) for i in range(6)]
    assert scene.load_mask(6) is None  # outside --views
    assert mean_ious(masks, truth[:6])[PRODUCT] >= 0.85
    assert sorted(p.name for p in (bottle_scene / "masks").iterdir()) == [f"frame_{i:05d}.png" for i in range(6)]
    # Again: its own masks are the dataset's now, kept; --auto may replace what segment wrote.
    assert main(["segment", str(bottle_scene), "--views", "0:6", "--auto"]) == 0
    # A mask file that segment did not write is never replaced.
    mine = bottle_scene / "masks" / "frame_00007.png"
    Image.fromarray(np.zeros((150, 200), np.uint8)).save(mine)
    before = mine.read_bytes()
    out = run_cli("segment", bottle_scene, "--views", "7")
    assert out.returncode == 1 and "Traceback" not in out.stderr
    error = out.stderr.strip().splitlines()[-1]
    assert error.startswith("vitrina segment: error:") and "was not written by vitrina segment" in error
    assert mine.read_bytes() == before
    assert datasets.load(bottle_scene).load_mask(7) is None
    assert not [p for p in bottle_scene.rglob(".*tmp*")]  # no staging files left behind


def test_save_to_a_new_scene_and_refusals(bottle, tmp_path):
    scene, _ = bottle
    seg = segment(scene, AUTOMATIC, frames=[1, 2])
    out = save(scene, seg, tmp_path / "two")
    written = datasets.load(out)
    assert len(written) == 2 and written.format == "vitrina"
    np.testing.assert_array_equal(written.load_mask(1), seg.labels[1])
    with pytest.raises(VitrinaError, match="exists"):
        save(scene, seg, tmp_path / "two")
    with pytest.raises(SegmentError, match="give -o OUT"):
        save(scene, seg)  # an in-memory scene has no transforms.json


def test_cli_errors_are_one_line(data_dir, tmp_path):
    dtu = data_dir / "dtu_scan65_800"
    for args, reason in (((dtu,), "give -o OUT"),
                         ((dtu, "-o", tmp_path / "x", "--views", "99"), "frame indices go from 0 to 48"),
                         ((dtu, "-o", tmp_path / "x", "--product-box", "1,2,3"), "x0,y0,z0,x1,y1,z1"),
                         ((dtu, "-o", dtu / "inside"), "would overlap the dataset"),
                         ((dtu, "-o", tmp_path / "x", "--masks", tmp_path / "none"), "does not exist")):
        out = run_cli("segment", *args)
        assert out.returncode == 1, args
        assert "Traceback" not in out.stderr and out.stderr.strip().count("\n") == 0, out.stderr
        assert reason in out.stderr, out.stderr
    assert not (tmp_path / "x").exists()
