"""Structure from motion on CPU through pycolmap: SIFT, matching, incremental mapping, undistortion,
and triangulation for captures whose poses are already known.

Everything here runs in a working folder (images as files, COLMAP's SQLite database, models), so
pycolmap does the heavy lifting; this module picks options, reads results back into vitrina's types
(:class:`~vitrina.datasets.Scene`, :class:`SparseModel`) and explains failures.
"""
from __future__ import annotations

import contextlib
import dataclasses
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from vitrina.datasets.colmap import read_colmap
from vitrina.datasets.scene import Scene
from vitrina.errors import CaptureError
from vitrina.images import to_rgb8
from vitrina.interrupts import import_pycolmap

pycolmap = import_pycolmap()  # keeps SIGTERM vitrina's (see vitrina.interrupts)

MATCHERS = ("exhaustive", "sequential")
CAMERA_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE")


@dataclass
class SparseModel:
    """The triangulated points of a reconstruction with their quality and where they were seen.

    ``points (P, 3)`` world, ``colors (P, 3)`` uint8, ``errors (P,)`` mean reprojection error in
    pixels, ``track_lengths (P,)`` number of images observing each point, ``observations``: per frame
    of the matching scene (same order), the ``(K,)`` indices of the points that frame observes.
    """

    points: np.ndarray
    colors: np.ndarray
    errors: np.ndarray
    track_lengths: np.ndarray
    observations: list[np.ndarray]

    def reliable(self, min_track: int = 3, max_error: float = 2.0) -> np.ndarray:
        """``(P,)`` bool: points seen in at least ``min_track`` images within ``max_error`` px."""
        return (self.track_lengths >= min_track) & (self.errors <= max_error)


@contextlib.contextmanager
def quiet_colmap(level: int = 2):
    """Silence COLMAP's INFO/WARNING logging (vitrina prints its own progress); errors still show."""
    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def sparse_model(rec: pycolmap.Reconstruction, names: list[str]) -> SparseModel:
    """Points of ``rec`` and, for each image name in ``names`` (file names in ``rec``), what it sees."""
    ids = list(rec.points3D.keys())
    index = {pid: k for k, pid in enumerate(ids)}
    pts = [rec.points3D[pid] for pid in ids]
    by_name = {img.name: img for img in rec.images.values()}
    observations = []
    for name in names:
        image = by_name[name]
        observations.append(np.array([index[p.point3D_id] for p in image.points2D if p.has_point3D()],
                                     dtype=np.int64))
    return SparseModel(points=np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3),
                       colors=np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3),
                       errors=np.array([p.error for p in pts], dtype=np.float64),
                       track_lengths=np.array([p.track.length() for p in pts], dtype=np.int64),
                       observations=observations)


def _extraction_options(max_features: int) -> pycolmap.FeatureExtractionOptions:
    options = pycolmap.FeatureExtractionOptions()
    options.sift.max_num_features = max_features
    return options


def reconstruct(image_dir: Path, work_dir: Path, names: list[str], *, camera_model: str = "SIMPLE_RADIAL",
                single_camera: bool = True, matcher: str = "exhaustive", max_features: int = 8192,
                seed: int = 0, log: Callable[[str], None] = lambda _msg: None,
                timings: dict | None = None) -> tuple[pycolmap.Reconstruction | None, Path]:
    """SIFT + matching + incremental mapping of the images ``names`` in ``image_dir``.

    Returns the largest model (most registered images; None when nothing registered) and the
    database path (for :func:`diagnose`). ``timings`` receives seconds per stage.
    """
    if matcher not in MATCHERS:
        raise CaptureError(f"unknown matcher '{matcher}'; choose one of: {', '.join(MATCHERS)}")
    if camera_model not in CAMERA_MODELS:
        raise CaptureError(f"unknown camera model '{camera_model}'; choose one of: {', '.join(CAMERA_MODELS)}")
    timings = {} if timings is None else timings
    db = work_dir / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE
    with quiet_colmap():
        pycolmap.set_random_seed(seed)
        log(f"features: SIFT on {len(names)} images (up to {max_features} each)")
        start = time.perf_counter()
        pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=mode, reader_options=reader,
                                  extraction_options=_extraction_options(max_features), device=pycolmap.Device.cpu)
        timings["features"] = time.perf_counter() - start

        n = len(names)
        start = time.perf_counter()
        if matcher == "exhaustive":
            log(f"matching: exhaustive, {n * (n - 1) // 2} pairs")
            pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = min(10, n - 1)
            log(f"matching: sequential, each frame with the next {pairing.overlap}")
            pycolmap.match_sequential(db, pairing_options=pairing, device=pycolmap.Device.cpu)
        timings["matching"] = time.perf_counter() - start

        options = pycolmap.IncrementalPipelineOptions()
        options.random_seed = seed
        options.min_model_size = 3  # small captures: keep any model, the largest is chosen below
        registered = [2]  # the callback fires per image added after the initial pair

        def next_image():
            registered[0] += 1
            log(f"mapping: {registered[0]} of {n} images placed")

        start = time.perf_counter()
        log("mapping: incremental SfM")
        models = pycolmap.incremental_mapping(db, image_dir, work_dir / "sparse", options=options,
                                              next_image_callback=next_image)
        timings["mapping"] = time.perf_counter() - start
    if not models:
        return None, db
    return max(models.values(), key=lambda r: r.num_reg_images()), db


def diagnose(db_path: Path, rec: pycolmap.Reconstruction | None, names: list[str],
             relative_sharpness: dict[str, float]) -> dict[str, str]:
    """The likely reason each image in ``names`` failed to register (name -> short cause).

    Blur when the image is clearly softer than the set; too little texture when SIFT found few
    keypoints compared with the others; otherwise too little overlap (few verified matches with the
    images that were placed).
    """
    database = pycolmap.Database.open(db_path)
    try:
        ids = {img.name: img.image_id for img in database.read_all_images()}
        keypoints = {name: database.num_keypoints_for_image(i) for name, i in ids.items()}
        pair_ids, inliers = database.read_two_view_geometry_num_inliers()
    finally:
        database.close()
    placed = set() if rec is None else {img.image_id for img in rec.images.values() if img.has_pose}
    best = dict.fromkeys(ids.values(), 0)  # image id -> most inliers with any placed image
    for pair_id, count in zip(pair_ids, inliers):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        if b in placed or not placed:
            best[a] = max(best[a], count)
        if a in placed or not placed:
            best[b] = max(best[b], count)
    median_keypoints = float(np.median(list(keypoints.values()))) if keypoints else 0.0
    causes = {}
    for name in names:
        kp = keypoints.get(name, 0)
        if relative_sharpness.get(name, 1.0) < 0.6:
            causes[name] = "blur"
        elif kp < max(200, 0.25 * median_keypoints):
            causes[name] = f"too little texture: {kp} features"
        else:
            causes[name] = f"too little overlap: {best.get(ids.get(name), 0)} matches with the placed images"
    return causes


def undistort(rec: pycolmap.Reconstruction, image_dir: Path, out_dir: Path,
              max_size: int) -> tuple[Scene, SparseModel]:
    """Undistorted, downscaled images (long side <= ``max_size`` px) and PINHOLE cameras of ``rec``.

    pycolmap writes ``out_dir/images`` (same file names) and ``out_dir/sparse``; the scene (SfM world
    frame, registered images sorted by name) is read back with vitrina's COLMAP reader.
    """
    model_dir = out_dir.parent / f"{out_dir.name}_model"
    model_dir.mkdir(parents=True, exist_ok=True)
    rec.write(model_dir)
    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = max_size
    with quiet_colmap():
        pycolmap.undistort_images(out_dir, model_dir, image_dir, undistort_options=options)
        undistorted = pycolmap.Reconstruction(out_dir / "sparse")
    scene = read_colmap(out_dir)
    return scene, sparse_model(undistorted, [p.name for p in scene.image_paths])


def _colmap_camera_model(distortion: np.ndarray) -> tuple[str, list[int]]:
    """COLMAP model for vitrina's ``[k1, k2, k3, k4, p1, p2]`` and the indices of its distortion params."""
    if not np.any(distortion):
        return "PINHOLE", []
    if distortion[2] == 0:
        return "OPENCV", [0, 1, 4, 5]  # k1, k2, p1, p2
    return "FULL_OPENCV", [0, 1, 4, 5, 2, 3, 3, 3]  # k1 k2 p1 p2 k3 k4 k5 k6; k4 is 0, so k4..k6 = 0


def triangulate_known_poses(scene: Scene, *, max_features: int = 8192, with_depth: bool = False,
                            min_track: int = 3, max_error: float = 2.0, seed: int = 0) -> Scene:
    """SfM points for a scene whose cameras are already known (Blender, DTU, LLFF, synth, ...).

    SIFT and exhaustive matching as in ``process``, then pycolmap's point triangulator with every
    pose and intrinsic held fixed, so the points are in the scene's own world frame and units.
    Returns a copy of ``scene`` with ``points (P, 3)`` and ``point_colors``; ``metadata["sparse"]``
    has counts and the mean reprojection error (px). With ``with_depth``, ``depths (N, H, W)``
    become the sparse depth of :func:`vitrina.sfm.depth.sparse_depth` (replacing any depth the
    scene had), from points with track >= ``min_track`` and error <= ``max_error`` px.
    Images are used as :meth:`Scene.load_image` gives them (RGBA composited on the background).
    Exhaustive matching is quadratic: meant for the 10-50 views of sparse-input benchmarks.
    """
    from vitrina.sfm.depth import sparse_depth  # depth imports this module for SparseModel

    cams = scene.cameras
    names = [f"{name}.png" for name in scene.frame_names()]
    with tempfile.TemporaryDirectory(prefix="vitrina-triangulate-") as tmp:
        work = Path(tmp)
        (work / "images").mkdir()
        for i, name in enumerate(names):
            cv2.imwrite(str(work / "images" / name), cv2.cvtColor(to_rgb8(scene.load_image(i)), cv2.COLOR_RGB2BGR))
        model, dist_index = _colmap_camera_model(cams.distortion[0])
        if any(_colmap_camera_model(d)[0] != model for d in cams.distortion):
            raise CaptureError("triangulation needs one distortion model for all cameras; undistort the images first")
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = model
        db = work / "database.db"
        with quiet_colmap():
            pycolmap.set_random_seed(seed)
            # one thread each for SIFT and matching: threaded, either gives different points run to run
            # even with the seed set (lego-20: 282-290 points, which moved a test's step-0 loss across
            # its bound); single-threaded, 292 every time, for ~3 s more on 20 views
            extraction = _extraction_options(max_features)
            extraction.num_threads = 1
            pycolmap.extract_features(db, work / "images", image_names=names,
                                      camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
                                      extraction_options=extraction, device=pycolmap.Device.cpu)
            # The database's ids (camera = rig, image = frame) are reused so the triangulator finds them.
            rec = pycolmap.Reconstruction()
            database = pycolmap.Database.open(db)
            try:
                for image in database.read_all_images():
                    k = names.index(image.name)
                    camera = database.read_camera(image.camera_id)
                    camera.params = [cams.fx[k], cams.fy[k], cams.cx[k], cams.cy[k],
                                     *(cams.distortion[k][j] for j in dist_index)]
                    database.update_camera(camera)
                    rec.add_camera_with_trivial_rig(camera)
                    rec.add_image_with_trivial_frame(
                        pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image.image_id),
                        pycolmap.Rigid3d(cams.w2c_cv(k)[:3, :4]))
            finally:
                database.close()
            matching = pycolmap.FeatureMatchingOptions()
            matching.num_threads = 1
            pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
            (work / "triangulated").mkdir()
            rec = pycolmap.triangulate_points(rec, db, work / "images", work / "triangulated",
                                              refine_intrinsics=False)
        model_points = sparse_model(rec, names)
    out = dataclasses.replace(scene, points=model_points.points, point_colors=model_points.colors,
                              metadata=dict(scene.metadata) | {"sparse": {
                                  "points": len(model_points.points),
                                  "reliable_points": int(model_points.reliable(min_track, max_error).sum()),
                                  "mean_track_length": float(np.mean(model_points.track_lengths)) if len(
                                      model_points.points) else 0.0,
                                  "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error())}})
    if with_depth:
        out.depths = sparse_depth(cams, model_points, min_track, max_error)
        out.depth_paths = None
        out.depth_encoding = "mm16"
    return out


def scene_points(scene: Scene, frames=None, source: str = "auto", min_points: int = 1):
    """``(points (P, 3), colors (P, 3) uint8, where)``: the scene's own sparse points (``source``
    "scene", or "auto" when it has ``min_points``), else SfM points triangulated on ``frames`` (default:
    all) with the poses held fixed; ``where`` says which. A failed triangulation is a :class:`CaptureError`."""
    if source == "scene" or (source == "auto" and scene.points is not None and len(scene.points) >= min_points):
        return scene.points, scene.point_colors, "scene"
    try:
        sparse = triangulate_known_poses(scene if frames is None else scene.subset(frames))
    except RuntimeError as exc:  # pycolmap reports its failures as RuntimeError
        raise CaptureError(str(exc).strip().splitlines()[0] if str(exc).strip() else "SfM failed") from None
    return sparse.points, sparse.point_colors, "triangulated"
