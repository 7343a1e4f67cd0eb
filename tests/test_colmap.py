"""The COLMAP reader against pycolmap itself, on a model built from the real fern capture."""
import numpy as np
import pycolmap
import pytest

from vitrina import datasets
from vitrina.datasets import DatasetError

K1 = 0.01975  # fern's SIMPLE_RADIAL distortion (sparse/0/cameras.bin)


@pytest.fixture(scope="module")
def fern_model(data_dir, tmp_path_factory):
    """A binary COLMAP model of fern (images_8): LLFF poses, SIMPLE_RADIAL camera, 500 of its points.

    Image ids are assigned in reverse name order, as COLMAP does not keep filename order.
    """
    llff = datasets.load(data_dir / "llff_fern")
    root = tmp_path_factory.mktemp("fern_colmap")
    (root / "images").symlink_to(data_dir / "llff_fern" / "images_8")
    rec = pycolmap.Reconstruction()
    cams = llff.cameras
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=int(cams.width[0]), height=int(cams.height[0]),
                             params=[cams.fx[0], cams.cx[0], cams.cy[0], K1], camera_id=1)
    rec.add_camera_with_trivial_rig(camera)
    n = len(llff)
    for k in range(n):
        image = pycolmap.Image(name=llff.image_paths[k].name, camera_id=1, image_id=n - k)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cams.w2c_cv(k)[:3, :4]))
    for xyz, rgb in zip(llff.points[::20], llff.point_colors[::20]):
        rec.add_point3D(xyz, pycolmap.Track(), rgb)
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(root / "sparse" / "0"))
    return root, llff, rec


def test_colmap_reader_matches_pycolmap_projection(fern_model):
    root, llff, rec = fern_model
    assert datasets.detect_format(root) == "colmap"
    scene = datasets.load(root)
    assert scene.format == "colmap" and len(scene) == 20
    assert [p.name for p in scene.image_paths] == [p.name for p in llff.image_paths]  # sorted by name
    assert all(p.exists() for p in scene.image_paths)
    np.testing.assert_allclose(scene.cameras.c2w, llff.cameras.c2w, atol=1e-9)
    np.testing.assert_allclose(scene.cameras.distortion[:, 0], K1)
    assert len(scene.points) == 505
    camera = rec.cameras[1]
    for image in rec.images.values():
        k = [p.name for p in scene.image_paths].index(image.name)
        cam_points = scene.points @ image.cam_from_world().rotation.matrix().T + image.cam_from_world().translation
        expected = np.array(camera.img_from_cam(cam_points))
        uv, depth = scene.cameras.project(scene.points, k)
        front = depth > 0
        np.testing.assert_allclose(uv[front], expected[front], atol=1e-6)


def test_colmap_damaged_model_is_one_line_error(fern_model, tmp_path):
    root, _, _ = fern_model
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        data = (root / "sparse" / "0" / name).read_bytes()
        (tmp_path / "sparse" / "0" / name).write_bytes(data[: len(data) // 2] if name == "images.bin" else data)
    with pytest.raises(DatasetError, match="cannot read COLMAP model"):
        datasets.load(tmp_path)


@pytest.mark.parametrize("model,params", [
    ("OPENCV", [500.0, 510.0, 320.0, 240.0, 0.05, -0.02, 0.003, -0.002]),
    ("RADIAL", [500.0, 320.0, 240.0, -0.08, 0.01]),
    ("PINHOLE", [500.0, 510.0, 321.0, 239.0]),
])
def test_camera_models_project_like_pycolmap(model, params):
    from vitrina.cameras import CV_TO_GL, Cameras
    from vitrina.datasets.colmap import intrinsics_from_colmap

    camera = pycolmap.Camera(model=model, width=640, height=480, params=params)
    fx, fy, cx, cy, dist = intrinsics_from_colmap(camera)
    cams = Cameras((np.eye(4) @ CV_TO_GL)[None], fx, fy, cx, cy, 640, 480, [dist])
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-1.5, 1.5, (300, 2)), rng.uniform(2, 5, 300)]  # in front (OpenCV +z)
    np.testing.assert_allclose(cams.project(points, 0)[0], np.array(camera.img_from_cam(points)), atol=1e-6)
