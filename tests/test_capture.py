"""vitrina.capture and `vitrina process`: intake checks, SfM accuracy against known poses, the scene/
it writes, failure messages, and triangulation for posed datasets.

Small inputs keep this file near a minute on two cores: fern at 504x378 (images_8), synth at 400x300.
The full acceptance runs (DTU, images_4 speed, robustness) are in bench/capture.py.
"""
import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
from PIL import Image

from vitrina import datasets
from vitrina.capture import CaptureConfig, CaptureError, intake, process
from vitrina.cli import main
from vitrina.sfm import pose_errors, triangulate_known_poses
from vitrina.segment import class_ious

FERN_ROTATION_DEG, FERN_CENTER_REL = 1.0, 0.02  # the capture's acceptance bounds


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "vitrina", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def write_rgb(path, rgb):
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def errors_against(scene, ref, index_of):
    """Pose errors of ``scene`` against ``ref``, frames matched by ``index_of(stem) -> ref index``."""
    idx = [index_of(p.stem) for p in scene.image_paths]
    return pose_errors(scene.cameras.c2w, ref.cameras.c2w[idx])


@pytest.fixture(scope="module")
def fern(data_dir):
    return datasets.load(data_dir / "llff_fern")  # images_8, 504x378


@pytest.fixture(scope="module")
def fern_out(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("fern") / "scene"
    assert main(["process", str(data_dir / "llff_fern" / "images_8"), "-o", str(out)]) == 0
    return out


# ---- the whole chain on real photos ---------------------------------------------------------------

def test_fern_all_registered_within_pose_bounds(fern_out, fern):
    scene = datasets.load(fern_out)
    assert len(scene) == 20
    assert [p.stem for p in scene.image_paths] == [p.stem for p in fern.image_paths]  # stems kept
    err = errors_against(scene, fern, lambda stem: int(stem[-3:]))
    summary = err.summary()
    assert summary["rotation_median_deg"] <= FERN_ROTATION_DEG
    assert summary["center_median_rel"] <= FERN_CENTER_REL
    report = json.loads((fern_out / "capture_report.json").read_text())
    assert report["counts"] == {"images": 20, "registered": 20, "not_registered": 0, "dropped": 0, "skipped_files": 0}
    assert 0 < report["sfm"]["mean_reprojection_error_px"] < 1.5
    assert set(report["timings_s"]) >= {"intake", "checks", "features", "matching", "mapping", "undistort", "write"}


def test_fern_scene_is_undistorted_normalised_with_sparse_depth(fern_out):
    scene = datasets.load(fern_out)
    cams = scene.cameras
    assert not cams.is_distorted.any()
    w, h = Image.open(scene.image_paths[0]).size
    assert (w, h) == (cams.width[0], cams.height[0]) and max(w, h) <= 800
    # +z up: the cameras' mean up vector; what they look at near the origin; the region in the unit box.
    up = cams.c2w[:, :3, 1].mean(0)
    assert up[2] / np.linalg.norm(up) > 0.999
    report = json.loads((fern_out / "capture_report.json").read_text())
    matrix = np.array(report["normalization"]["scene_from_sfm"])
    assert np.allclose(matrix[:3, :3] @ matrix[:3, :3].T, report["normalization"]["scale"] ** 2 * np.eye(3))
    assert np.mean(np.all(np.abs(scene.points) <= 1.0, axis=1)) > 0.75
    np.testing.assert_allclose(scene.scene_box, [[-1, -1, -1], [1, 1, 1]])
    # Sparse depth: every view has some, and each depth pixel back-projects onto a cloud point.
    from scipy.spatial import cKDTree

    tree = cKDTree(scene.points)
    for i in (0, 10, 19):
        depth = scene.load_depth(i)
        rows, cols = np.nonzero(depth)
        assert len(rows) >= 100
        origins, dirs = cams.pixel_rays(i, np.stack([cols + 0.5, rows + 0.5], -1))
        gap, _ = tree.query(origins + depth[rows, cols, None] * dirs)
        # within a pixel of the point (it was rounded into one) plus the 1e-3 depth quantisation
        pixel = depth[rows, cols] / cams.fx[i]
        assert np.median(gap / (pixel + 1e-3)) < 1.0


def test_existing_output_is_refused_and_left_alone(fern_out, data_dir):
    before = (fern_out / "transforms.json").stat().st_mtime_ns
    out = run_cli("process", data_dir / "llff_fern" / "images_8", "-o", fern_out)
    assert out.returncode == 1
    assert out.stderr.strip().count("\n") == 0 and "exists" in out.stderr and "--overwrite" in out.stderr
    assert (fern_out / "transforms.json").stat().st_mtime_ns == before


def test_video_takes_sharp_frames_and_overwrites_only_when_asked(data_dir, fern, tmp_path):
    """A 60-frame clip of fern in which 2 of every 3 frames are motion-blurred: --frames 10 must take
    sharp frames only, match them sequentially and place them as accurately as the photos."""
    clip = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"mp4v"), 10, (504, 378))
    for path in fern.image_paths:
        bgr = cv2.imread(str(path))
        for k in range(3):
            writer.write(bgr if k == 1 else cv2.GaussianBlur(bgr, (0, 0), 3))
    writer.release()
    out = tmp_path / "scene"
    out.mkdir()
    (out / "mine.txt").write_text("not vitrina's")
    assert main(["process", str(clip), "-o", str(out), "--frames", "10"]) == 1  # exists, no --overwrite
    assert main(["process", str(clip), "-o", str(out), "--frames", "10", "--overwrite"]) == 1  # not vitrina's
    assert (out / "mine.txt").read_text() == "not vitrina's"
    (out / "mine.txt").unlink()
    assert main(["process", str(clip), "-o", str(out), "--frames", "10"]) == 0
    assert main(["process", str(clip), "-o", str(out), "--frames", "10", "--overwrite"]) == 0  # vitrina's own
    report = json.loads((out / "capture_report.json").read_text())
    assert report["kind"] == "video" and report["sfm"]["matcher"] == "sequential"
    frames = [int(im["name"].split("_")[1]) for im in report["images"]]
    assert len(frames) == 10 and all(f % 3 == 1 for f in frames)  # the sharp frame of each triple
    assert report["counts"]["registered"] == 10
    err = errors_against(datasets.load(out), fern, lambda stem: int(stem.split("_")[1]) // 3)
    assert err.summary()["rotation_median_deg"] <= FERN_ROTATION_DEG
    assert err.summary()["center_median_rel"] <= FERN_CENTER_REL


# ---- intake and checks (no SfM) ------------------------------------------------------------------

def test_intake_orients_checks_and_skips(fern, tmp_path):
    photos, work = tmp_path / "photos", tmp_path / "work"
    photos.mkdir()
    work.mkdir()
    rgb = [np.asarray(Image.open(p).convert("RGB")) for p in fern.image_paths[:12]]
    for k, img in enumerate(rgb[:8]):
        Image.fromarray(img).save(photos / f"p{k:02d}.png")
    # Stored sideways with EXIF orientation 6 ("rotate 90 degrees clockwise to view").
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(np.rot90(rgb[8], 1)).save(photos / "p08.jpg", exif=exif, quality=95)
    write_rgb(photos / "p09.png", cv2.GaussianBlur(rgb[9], (0, 0), 2))  # blurred
    over = rgb[10].copy()
    over[:300] = 255  # 80% blown out
    write_rgb(photos / "p10.png", over)
    write_rgb(photos / "p11.png", cv2.resize(rgb[11], (400, 300)))  # another size
    (photos / "notes.txt").write_text("shot list")
    (photos / "broken.jpg").write_bytes((photos / "p08.jpg").read_bytes()[:500])
    Image.fromarray(rgb[0]).save(photos / "p00.jpg")  # same stem as p00.png

    logged = []
    shots, skipped = intake.read_photos(photos, work, 1024, 800, logged.append)
    assert {s["file"] for s in skipped} == {"notes.txt", "broken.jpg", "p00.png"}  # sorted: p00.jpg came first
    rotated = next(s for s in shots if s.name == "p08")
    assert rotated.size == (504, 378)
    copy = cv2.cvtColor(cv2.imread(str(rotated.path)), cv2.COLOR_BGR2RGB).astype(float)
    assert np.abs(copy - rgb[8]).mean() < 3.0  # upright again (JPEG noise only)
    intake.check_shots(shots, blur_threshold=0.3, clipped_threshold=0.5, drop_blurry=True)
    dropped = {s.name: s.reason for s in shots if s.status == "dropped"}
    assert set(dropped) == {"p09", "p10", "p11"}
    assert "blurred" in dropped["p09"] and "exposed" in dropped["p10"] and "400x300" in dropped["p11"]
    assert any("broken.jpg" in line for line in logged)


def test_too_few_usable_images_is_one_line_error(fern, tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for path in fern.image_paths[:7]:
        shutil.copy(path, photos)
    out = run_cli("process", photos, "-o", tmp_path / "scene")
    assert out.returncode == 1 and "Traceback" not in out.stderr
    error = out.stderr.strip().splitlines()[-1]  # after the progress lines, the reason in one line
    assert error.startswith("vitrina process: error: only 7 usable images") and "at least 8" in error
    assert not (tmp_path / "scene").exists()
    assert run_cli("process", tmp_path / "missing", "-o", tmp_path / "scene").returncode == 1
    refused = run_cli("process", photos, "-o", photos)
    assert refused.returncode == 1 and "would replace the input" in refused.stderr


def test_unplaced_images_are_named_with_a_cause(fern, tmp_path):
    """5 fern photos + 4 unrelated textured images (as sharp as the photos): 5 of 9 placed is under
    60%, so the capture fails and names the 4 with the likely cause."""
    photos = tmp_path / "photos"
    photos.mkdir()
    for path in fern.image_paths[:5]:
        shutil.copy(path, photos)
    rng = np.random.default_rng(0)
    for k in range(4):
        noise = rng.integers(0, 256, (189, 252, 3), dtype=np.uint8)
        write_rgb(photos / f"other{k}.png", cv2.resize(noise, (504, 378), interpolation=cv2.INTER_CUBIC))
    with pytest.raises(CaptureError) as info:
        process(photos, tmp_path / "scene", CaptureConfig(max_features=2048))
    message = str(info.value)
    assert "\n" not in message and "5 of 9" in message
    assert all(f"other{k}.png (too little overlap" in message for k in range(4))
    assert not (tmp_path / "scene").exists()


# ---- synthetic ground truth -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def synth():
    from vitrina.synth import SynthConfig, render_static

    return render_static(SynthConfig(n_views=20, width=400, height=300))


def test_synth_capture_rotation_error_and_product_at_origin(synth, tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(len(synth)):
        write_rgb(photos / f"view_{i:02d}.png", np.round(np.clip(synth.load_image(i), 0, 1) * 255).astype(np.uint8))
    report = process(photos, tmp_path / "scene")
    assert report["counts"]["registered"] == 20
    scene = datasets.load(tmp_path / "scene")
    err = errors_against(scene, synth, lambda stem: int(stem.split("_")[1]))
    assert err.summary()["rotation_median_deg"] <= 0.5
    # Normalisation in the synth world: the origin lands on the product, +z on the world's +z, and the
    # product's exact surface points (depth of product-labelled pixels) fit the unit box.
    sim3 = err.sim3  # scene -> synth world
    assert np.linalg.norm(sim3[:3, 3] - [0.0, 0.0, 0.0]) < 0.15
    z = sim3[:3, :3] @ [0.0, 0.0, 1.0]
    assert z[2] / np.linalg.norm(z) > np.cos(np.radians(2.0))
    inverse = np.linalg.inv(sim3)
    product = []
    for i in range(0, 20, 5):
        rows, cols = np.nonzero(synth.load_mask(i) == datasets.PRODUCT)
        origins, dirs = synth.cameras.pixel_rays(i, np.stack([cols + 0.5, rows + 0.5], -1))
        product.append(origins + synth.load_depth(i)[rows, cols, None] * dirs)
    product = np.concatenate(product) @ inverse[:3, :3].T + inverse[:3, 3]
    assert np.abs(product).max() <= 1.0 and np.ptp(product, axis=0).max() > 0.8  # fits, and fills it
    # process segments the views (vitrina.segment): masks/ against the exact labels (measured: product
    # 0.68-0.87, its brown strap is the floor's color; stand 0.98; at 399x299 after undistortion).
    assert report["segment"]["sources"]["automatic"] == 20 and report["segment"]["geometry"]["stand"]
    ious = []
    for k, path in enumerate(scene.image_paths):
        mask = scene.load_mask(k)
        truth = synth.load_mask(int(path.stem.split("_")[1]))
        truth = cv2.resize(truth, mask.shape[::-1], interpolation=cv2.INTER_NEAREST)
        ious.append(class_ious(mask, truth))
    assert np.mean([v[datasets.PRODUCT] for v in ious]) >= 0.6 and np.mean([v[datasets.STAND] for v in ious]) >= 0.8


def depth_relative_errors(sparse: np.ndarray, truth: np.ndarray) -> np.ndarray:
    known = (sparse > 0) & (truth > 0)
    return np.abs(sparse[known] - truth[known]) / truth[known]


def test_triangulate_known_poses_synth_points_on_surfaces(synth):
    sub = synth.subset(np.arange(0, 20, 2))
    out = triangulate_known_poses(sub, with_depth=True)
    np.testing.assert_array_equal(out.cameras.c2w, sub.cameras.c2w)
    assert out.metadata["sparse"]["reliable_points"] >= 200
    errors = np.concatenate([depth_relative_errors(out.depths[i], sub.load_depth(i)) for i in range(len(sub))])
    assert len(errors) >= 500
    assert np.median(errors) < 0.005 and np.percentile(errors, 90) < 0.02  # on the exact surfaces


def test_triangulate_known_poses_lego_inside_the_object(data_dir):
    """Blender lego, 20 test views (they have depth maps): points land inside the alpha masks and their
    sparse depth matches Blender's (8-bit, steps of 8/255 units)."""
    lego = datasets.load(data_dir / "blender_lego_400").split("test")
    sub = lego.subset(np.arange(0, 200, 10))
    out = triangulate_known_poses(sub, with_depth=True)
    assert out.metadata["sparse"]["points"] >= 50
    kernel = np.ones((5, 5), np.uint8)
    for i in range(len(sub)):
        alpha = cv2.dilate((sub.load_rgba(i)[..., 3] > 0.5).astype(np.uint8), kernel)
        uv, z = out.cameras.project(out.points, i)
        inside = (z > 0) & np.all((uv >= 0) & (uv < 400), axis=1)
        assert inside.mean() > 0.95
        assert alpha[uv[inside, 1].astype(int), uv[inside, 0].astype(int)].mean() > 0.9
    errors = np.concatenate([depth_relative_errors(out.depths[i], sub.load_depth(i)) for i in range(len(sub))])
    assert len(errors) >= 100 and np.median(errors) < 0.01


# ---- metrics --------------------------------------------------------------------------------------

def test_pose_errors_recover_a_similarity_and_a_known_tilt():
    from scipy.spatial.transform import Rotation

    from vitrina.cameras import look_at

    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ref = np.stack([look_at([3 * np.cos(a), 3 * np.sin(a), 1.0 + 0.3 * np.sin(3 * a)], [0, 0, 0]) for a in angles])
    sim = np.eye(4)
    sim[:3, :3] = 0.37 * Rotation.from_euler("xyz", [20, -35, 110], degrees=True).as_matrix()
    sim[:3, 3] = [4.0, -2.0, 0.5]
    est = ref.copy()
    est[:, :3, 3] = ref[:, :3, 3] @ sim[:3, :3].T + sim[:3, 3]
    est[:, :3, :3] = sim[:3, :3] / 0.37 @ ref[:, :3, :3]
    est[3, :3, :3] = est[3, :3, :3] @ Rotation.from_euler("x", 2.0, degrees=True).as_matrix()  # one camera off by 2 deg
    err = pose_errors(est, ref)
    np.testing.assert_allclose(np.delete(err.rotation_deg, 3), 0.0, atol=1e-5)
    assert err.rotation_deg[3] == pytest.approx(2.0, abs=1e-5)
    np.testing.assert_allclose(err.center, 0.0, atol=1e-9)
    assert err.spread == pytest.approx(6.0, rel=0.02)
    np.testing.assert_allclose(err.sim3, np.linalg.inv(sim), atol=1e-9)
