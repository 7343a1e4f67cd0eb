"""Geometric priors: outlier filter, Poisson surface, prior depth maps, against synth's exact geometry."""
import numpy as np
import pytest

from vitrina.datasets import PRODUCT
from vitrina.priors import GeometryPriorConfig, build_geometry_prior, prior_depths
from vitrina.synth import SynthConfig, render_static
from vitrina.synth.render import SCENE_BOX


@pytest.fixture(scope="module")
def synth():
    return render_static(SynthConfig(product="bottle", width=160, height=120, n_views=12, n_test=2, n_points=3000,
                                     seed=2))


@pytest.fixture(scope="module")
def prior_and_outliers(synth):
    """The prior of the product-box part of the exact points, plus 5% uniform outliers around it."""
    inside = ((synth.points >= SCENE_BOX[0]) & (synth.points <= SCENE_BOX[1])).all(-1)
    points, colors = synth.points[inside], synth.point_colors[inside]
    rng = np.random.default_rng(0)
    outliers = rng.uniform(SCENE_BOX[0] * 1.6, SCENE_BOX[1] * 1.6, size=(len(points) // 20, 3))
    outliers = outliers[np.abs(outliers).max(1) > 0.65]  # clearly off every surface in the box
    all_points = np.concatenate([points, outliers])
    all_colors = np.concatenate([colors, np.zeros((len(outliers), 3), np.uint8)])
    return build_geometry_prior(all_points, all_colors), points, outliers


def test_outlier_filter_removes_scattered_points(prior_and_outliers):
    prior, points, outliers = prior_and_outliers
    kept = {tuple(p) for p in np.round(prior.points, 6)}
    removed_outliers = sum(tuple(p) not in kept for p in np.round(outliers, 6))
    removed_inliers = sum(tuple(p) not in kept for p in np.round(points, 6))
    assert removed_outliers >= 0.8 * len(outliers), (removed_outliers, len(outliers))
    assert removed_inliers <= 0.05 * len(points), removed_inliers


def test_surface_depth_matches_true_depth_on_held_out_views(synth, prior_and_outliers):
    prior, _, _ = prior_and_outliers
    test = synth.splits["test"]
    points_depth, surface = prior_depths(prior, synth.cameras, test, tolerance=0.02)
    for n, i in enumerate(test):
        truth, product = synth.load_depth(i), synth.load_mask(i) == PRODUCT
        hit = product & (surface[n] > 0)
        assert hit.sum() >= 0.8 * product.sum()  # the surface covers the product (measured 86-88%)
        error = np.abs(surface[n][hit] - truth[hit])
        assert np.median(error) < 0.01, np.median(error)  # scene units (measured 0.005); the product is ~0.5 tall
        seen = points_depth[n] > 0
        # visible points only: their depth is the true depth of the pixel they fall in (to a pixel)
        assert seen.sum() > 50 and np.median(np.abs(points_depth[n][seen] - truth[seen])) < 0.01


def test_dense_points_lie_on_the_surface(synth, prior_and_outliers):
    prior, _, _ = prior_and_outliers
    from scipy.spatial import cKDTree

    # the true surface: every pixel of every view back-projected with its exact depth
    surface = []
    for i in range(len(synth)):
        h, w = synth.load_depth(i).shape
        rows, cols = np.mgrid[0:h, 0:w]
        o, d = synth.cameras.pixel_rays(i, np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], -1))
        surface.append(o + synth.load_depth(i).reshape(-1, 1) * d)
    surface = np.concatenate(surface)
    distance, _ = cKDTree(surface).query(prior.dense_points)
    assert len(prior.dense_points) == GeometryPriorConfig().dense_points
    # measured: median 0.0075, 90% 0.024 scene units (453 sparse points in a 1.2-unit box)
    assert np.median(distance) < 0.01 and np.quantile(distance, 0.9) < 0.04, np.quantile(distance, [0.5, 0.9])


def test_too_few_points_give_no_prior():
    assert build_geometry_prior(np.random.default_rng(0).normal(size=(20, 3)), None) is None


def test_a_flat_cloud_gives_no_prior_rather_than_an_error():
    flat = np.random.default_rng(1).uniform(-1, 1, size=(400, 3)) * [1, 1, 0]  # qhull cannot orient a plane
    prior = build_geometry_prior(flat, None)
    assert prior is None or len(prior.triangles) > 0
