import numpy as np
import pytest

from vitrina.cameras import Cameras, distort, focal_from_fov, look_at, undistort


def _camera(distortion=None):
    c2w = look_at([2.0, -3.0, 1.5], [0.1, 0.2, 0.0])
    return Cameras(c2w[None], 500.0, 520.0, 320.5, 239.5, 640, 480, distortion)


def test_look_at_points_the_camera_at_its_target():
    cam = _camera()
    uv, depth = cam.project(np.array([[0.1, 0.2, 0.0]]), 0)
    np.testing.assert_allclose(uv[0], [320.5, 239.5], atol=1e-9)
    np.testing.assert_allclose(depth[0], np.linalg.norm([1.9, -3.2, 1.5]), rtol=1e-12)
    # OpenGL: the camera's +y axis points up in the world when the world up is +z
    assert cam.c2w[0, 2, 1] > 0
    np.testing.assert_allclose(cam.c2w[0, :3, :3] @ cam.c2w[0, :3, :3].T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("distortion", [None, [0.05, -0.02, 0.003, 0.0, 0.001, -0.0015], [-0.12, 0.0, 0, 0, 0, 0]])
def test_rays_and_projection_are_inverse(distortion):
    cam = _camera(distortion)
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [640, 480], size=(500, 2))
    depth = rng.uniform(0.5, 5.0, size=500)
    origins, dirs = cam.pixel_rays(0, uv)
    points = origins + depth[:, None] * dirs
    uv_back, depth_back = cam.project(points, 0)
    np.testing.assert_allclose(uv_back, uv, atol=1e-6)
    np.testing.assert_allclose(depth_back, depth, rtol=1e-10)


def test_undistort_inverts_distort():
    params = np.array([0.08, -0.03, 0.01, 0, 0.002, 0.001])
    xy = np.random.default_rng(1).uniform(-0.6, 0.6, size=(1000, 2))
    np.testing.assert_allclose(undistort(distort(xy, params), params), xy, atol=1e-9)


def test_scaled_cameras_project_to_scaled_pixels():
    cam = _camera()
    half = cam.scaled(0.5)
    points = np.random.default_rng(2).normal(size=(50, 3)) * 0.3
    np.testing.assert_allclose(half.project(points, 0)[0], cam.project(points, 0)[0] * 0.5, atol=1e-9)
    assert (half.width[0], half.height[0]) == (320, 240)


def test_fisheye_is_refused():
    with pytest.raises(ValueError, match="fisheye"):
        _camera([0, 0, 0, 0.1, 0, 0])


def test_focal_from_fov():
    assert focal_from_fov(np.pi / 2, 800) == pytest.approx(400.0)


def test_view_spread_tells_a_forward_facing_capture_from_cameras_around_an_object(data_dir):
    from vitrina.datasets import load

    fern = load(data_dir / "llff_fern").cameras
    lego = load(data_dir / "blender_lego_400")
    assert fern.view_spread_degrees() < 15.0  # 9.9 measured
    assert lego.cameras[lego.splits["train"][0:100:5]].view_spread_degrees() > 60.0  # 92.3
    assert _camera().view_spread_degrees() == pytest.approx(0.0, abs=1e-4)
