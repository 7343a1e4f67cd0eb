"""Training end to end on a tiny synthetic capture: the held-out product region must be learned."""
import numpy as np
import pytest

from vitrina.evaluate import psnr
from vitrina.fields.grid import GridFieldConfig
from vitrina.synth import SynthConfig, render_static
from vitrina.train import SEMANTIC_WEIGHTS, TrainConfig, Trainer


@pytest.fixture(scope="module")
def trained():
    scene = render_static(SynthConfig(product="box", width=120, height=90, n_views=16, n_test=3, seed=1))
    config = TrainConfig(budget_minutes=5, max_steps=700, rays_per_step=2048,
                         resolution_schedule=((0.0, 48), (0.4, 80)), log_every=10_000)
    trainer = Trainer(scene, config, log=lambda record: None)
    untrained = [trainer.render_frame(i) for i in scene.splits["test"]]
    trainer.fit()
    return scene, trainer, untrained


def test_held_out_product_psnr(trained):
    scene, trainer, untrained = trained
    learned, baseline = [], []
    for i, before in zip(scene.splits["test"], untrained):
        gt, product = scene.load_image(i), scene.load_mask(i) == 2
        learned.append(psnr(trainer.render_frame(i), gt, product))
        baseline.append(psnr(before, gt, product))
    assert trainer.step == 700 and trainer.field.resolution == 80
    assert np.mean(learned) >= 22.0, learned  # 24.5 dB measured (18.2 before the density lr and entropy)
    assert np.mean(learned) >= np.mean(baseline) + 3.0, (learned, baseline)  # untrained: 16.6 dB


def test_occupancy_carves_empty_space(trained):
    _, trainer, _ = trained
    assert 0.05 < trainer.occupancy.fraction < 0.9


@pytest.fixture(scope="module")
def small_scene():
    return render_static(SynthConfig(product="watch", width=80, height=60, n_views=10, n_test=1, seed=3))


def _trainer(scene, **overrides):
    config = TrainConfig(**({"budget_minutes": 5, "max_steps": 100, "rays_per_step": 1024, "log_every": 10_000,
                             "resolution_schedule": ((0.0, 48),)} | overrides))
    return Trainer(scene, config, log=lambda record: None)


def test_initialisation_from_dense_points_lowers_the_first_loss(data_dir):
    """The paper's claim on real data: loss at step 0 < 0.05 with initialisation vs 0.12-0.15 without."""
    from vitrina.sfm import triangulate_known_poses
    from vitrina.datasets import load

    scene = load(data_dir / "blender_lego_400")
    train = scene.splits["train"][0:100:5]  # 20 views: ~290 points (10 views give only 26)
    sparse = triangulate_known_poses(scene.subset(train))
    scene.points, scene.point_colors = sparse.points, sparse.point_colors
    losses = {}
    for init in (False, True):
        trainer = Trainer(scene, TrainConfig(max_steps=1, init_from_points=init, depth_prior=False), train,
                          log=lambda record: None)
        trainer.fit()
        losses[init] = trainer.initial_loss
    assert losses[True] < 0.05 and losses[False] > 0.1, losses  # measured 0.046 vs 0.114


def test_semantic_weights_and_depth_prior_reach_the_rays(small_scene):
    trainer = _trainer(small_scene, depth_prior=True, semantic_weights=SEMANTIC_WEIGHTS)
    masks = np.concatenate([small_scene.load_mask(i).reshape(-1) for i in trainer.train_frames])
    expected = np.array([0.1, 0.2, 0.7], np.float32)[masks]
    assert np.array_equal(trainer.rays.weight.numpy(), expected)
    confident = (trainer.rays.depth_confidence == 1.0).numpy()
    assert confident.sum() > 200
    # the prior distance of the rays with an SfM point is the true one (synth's points are exact)
    depth = np.concatenate([small_scene.load_depth(i).reshape(-1) for i in trainer.train_frames])
    truth = depth / trainer.rays.z_scale.numpy()
    assert np.median(np.abs(trainer.rays.depth.numpy()[confident] - truth[confident])) < 0.01
    assert _trainer(small_scene).rays.weight is None  # uniform by default (docs/benchmarks.md, priors ablation)


def test_loss_phases_and_learning_rate_schedule(small_scene):
    trainer = _trainer(small_scene, init_from_points=False, depth_prior=False)
    assert trainer.loss_weights(0.0) == trainer.loss_weights(0.39) == (0.5, 0.4, 0.1)
    assert trainer.loss_weights(0.41) == trainer.loss_weights(1.0) == (0.3, 0.6, 0.1)
    assert trainer.learning_rate(0.0) == pytest.approx(0.1)
    assert trainer.learning_rate(0.34) == pytest.approx(0.1 * 0.9)  # 3 decays over the budget
    assert trainer.learning_rate(0.5) == pytest.approx(0.1 * 0.9)
    assert trainer.learning_rate(0.7) == pytest.approx(0.1 * 0.9 ** 2)
    # the anneal: over the last 20 % of the budget, exponentially down to a tenth
    assert trainer.learning_rate(0.9) == pytest.approx(0.1 * 0.9 ** 2 * 0.1 ** 0.5)
    assert trainer.learning_rate(0.999) == pytest.approx(0.1 * 0.9 ** 2 * 0.1 ** 0.995)
    trainer.train_step(trainer.learning_rate(0.5), 0.5)
    lrs = {id(p): g["lr"] for g in trainer.optimizer.param_groups for p in g["params"]}
    assert lrs[id(trainer.field.density)] == pytest.approx(1.5 * 0.9)  # density moves 15x faster
    assert lrs[id(trainer.field.color)] == pytest.approx(0.1 * 0.9)
    # view-dependent color moves at a quarter of the rate; an environment map keeps lr
    trainer = _trainer(small_scene, init_from_points=False, background="envmap", field=GridFieldConfig(sh_degree=1))
    trainer.train_step(trainer.learning_rate(0.5), 0.5)
    lrs = {id(p): g["lr"] for g in trainer.optimizer.param_groups for p in g["params"]}
    assert lrs[id(trainer.field.color)] == pytest.approx(0.025 * 0.9)
    assert lrs[id(trainer.field.density)] == pytest.approx(1.5 * 0.9)
    assert all(lrs[id(p)] == pytest.approx(0.1 * 0.9) for p in trainer.envmap.parameters())


def test_opacity_entropy_makes_rays_end_on_a_surface_or_pass(small_scene):
    """The fog regulariser: after equal training, the rays' opacities are closer to 0 or 1."""
    from vitrina.render.views import render_image

    entropies = {}
    for weight in (0.0, 1.0):
        trainer = _trainer(small_scene, init_from_points=False, max_steps=150, opacity_entropy=weight)
        trainer.fit()
        o = np.clip(render_image(trainer.field, small_scene.cameras, 0, trainer.sample_step, trainer.occupancy,
                                 trainer.envmap, trainer.config.early_stop)["opacity"], 1e-5, 1 - 1e-5)
        entropies[weight] = float(np.mean(-o * np.log(o) - (1 - o) * np.log(1 - o)))
    assert entropies[1.0] < 0.7 * entropies[0.0], entropies  # measured 0.55 vs 0.0001


def test_convergence_stops_training_after_a_tail(small_scene):
    trainer = _trainer(small_scene, init_from_points=False, depth_prior=False, max_steps=10_000,
                       converge_window=20, converge_tol=10.0, converge_tail=7)  # any change counts as converged
    fit = trainer.fit()
    assert fit["converged_at"] == 40 and fit["steps"] == 47
    assert trainer.learning_rate(0.0) == pytest.approx(0.01)  # the tail runs at a tenth of the rate


def test_growth_carries_the_optimiser_moments(small_scene):
    """A stage change keeps Adam's state (resampled like the grid), not a fresh optimiser."""
    trainer = _trainer(small_scene, occupancy_warmup=10 ** 6)
    for _ in range(5):
        trainer.train_step(0.05)
    old = trainer.optimizer.state[trainer.field.density]["exp_avg_sq"].clone()
    trainer.grow(48 * 2 - 1)  # same box, every old vertex is a new one: the moments survive exactly
    new = trainer.optimizer.state[trainer.field.density]["exp_avg_sq"]
    assert new.shape == (95 ** 3, 1) and float(new.min()) >= 0.0
    assert np.allclose(new.view(95, 95, 95)[::2, ::2, ::2].reshape(-1, 1).numpy(), old.numpy(), atol=1e-7)
    assert int(trainer.optimizer.state[trainer.field.density]["step"]) == 5


def test_sparse_growth_allocates_near_the_surface_and_keeps_the_image(small_scene):
    """Growing once occupancy is known allocates only vertices near occupied cells; the image stays
    what the dense growth gives, and training goes on with the empty vertex held constant."""
    import copy

    import torch

    trainer = _trainer(small_scene, occupancy_warmup=60, occupancy_every=20)
    for _ in range(80):
        trainer.train_step(0.05)
    dense = copy.deepcopy(trainer)  # (two trainers would differ: open3d's Poisson is not deterministic)
    dense.config.sparse = False
    occupied = trainer.occupancy.fraction
    trainer.grow(64)
    dense.grow(64)
    assert trainer.field.sparse and not dense.field.sparse
    allocated = (len(trainer.field.density) - 1) / 64 ** 3
    assert occupied < allocated < 0.6, (allocated, occupied)  # the occupied cells and a margin
    assert psnr(trainer.render_frame(0), dense.render_frame(0)) > 60.0
    for _ in range(10):
        record = trainer.train_step(0.05)
    assert np.isfinite(record["loss"]) and trainer.field.sparse
    assert torch.all(trainer.optimizer.state[trainer.field.density]["exp_avg"][0] == 0)


def test_box_around_the_points_lets_the_field_hold_the_room(small_scene):
    """A room's walls lie outside the scene box: only a field box around the sparse points can hold them
    (the environment map is at infinity, so walls it explains smear in views it was not fitted on)."""
    from vitrina.errors import VitrinaError

    points = small_scene.points
    scores = {}
    for box in ("scene", "points"):
        trainer = _trainer(small_scene, box=box, max_steps=300, resolution_schedule=((0.0, 64),))
        if box == "points":
            lo, hi = trainer.box.numpy()
            inside = ((points >= lo) & (points <= hi)).all(-1).mean()
            assert inside >= 0.99 and (lo <= small_scene.scene_box[0]).all() and (hi >= small_scene.scene_box[1]).all()
        trainer.fit()
        i = int(small_scene.splits["test"][0])
        room = small_scene.load_mask(i) == 0
        scores[box] = psnr(trainer.render_frame(i), small_scene.load_image(i), room)
    assert scores["points"] >= scores["scene"] + 2.0, scores
    bare = render_static(SynthConfig(product="watch", width=40, height=30, n_views=4, n_test=0, seed=3))
    bare.points = None
    with pytest.raises(VitrinaError, match="--box points needs"):
        _trainer(bare, box="points")


def test_forward_facing_capture_keeps_the_box_off_the_cameras_and_the_entropy_off(data_dir, small_scene):
    """fern: the scene box x 1.5 (the environment-map default) reaches back to the cameras, where fog in
    front of one camera explains that view alone; and the opacity entropy, meant for an object whose
    surroundings are background, keeps empty what a scene filling every ray needs filled."""
    from vitrina.datasets import load

    fern = load(data_dir / "llff_fern")
    centres = fern.cameras.centers[fern.splits["train"]]

    def cameras_inside(trainer):
        lo, hi = trainer.box.numpy()
        return int(((centres >= lo) & (centres <= hi)).all(-1).sum())

    auto = _trainer(fern, init_from_points=False, resolution_schedule=((0.0, 16),))
    assert auto.forward_facing and auto.opacity_entropy == 0.0 and auto.distortion == 0.0
    assert auto.field.ndc is not None  # by default in NDC (tests/test_ndc.py); in world space:
    world = _trainer(fern, init_from_points=False, ndc=False, resolution_schedule=((0.0, 16),))
    assert world.field.ndc is None and cameras_inside(world) == 0
    assert cameras_inside(_trainer(fern, init_from_points=False, ndc=False, box_scale=1.5,
                                   resolution_schedule=((0.0, 16),))) > 0
    around = _trainer(small_scene)  # cameras around the product: the entropy stays on
    assert not around.forward_facing and around.opacity_entropy == 0.05
    assert around.envmap is not None and around.distortion == 0.1  # and the distortion: on
    room = _trainer(small_scene, box="points")
    assert room.opacity_entropy == 0.0 and room.distortion == 0.0  # the room: the field holds everything
    # from an empty grid every ray starts near opacity 0, where the entropy would hold it
    assert _trainer(small_scene, init_from_points=False).opacity_entropy == 0.0
    assert _trainer(small_scene, opacity_entropy=0.2).opacity_entropy == 0.2  # set by hand: kept


def test_view_dependent_color_fits_the_glossy_dtu_skull(data_dir):
    """``--sh-degree 1`` on DTU at 200x150, 20 views, 800 steps: held-out views inside the mask beat RGB
    color by > 1 dB (measured 19.83 -> 22.20), the training views too (21.09 -> 23.87)."""
    from vitrina.datasets import load

    scene = load(data_dir / "dtu_scan65_800").downscaled(4)
    train = np.unique(np.linspace(0, len(scene) - 1, 20).round().astype(int))
    test = np.setdiff1d(np.arange(len(scene)), train)[::4]
    scores = {}
    for degree in (0, 1):
        config = TrainConfig(budget_minutes=5, max_steps=800, rays_per_step=2048, log_every=10_000,
                             resolution_schedule=((0.0, 32), (0.3, 64)), field=GridFieldConfig(sh_degree=degree))
        trainer = Trainer(scene, config, train, log=lambda record: None)
        trainer.fit()
        scores[degree] = [np.mean([psnr(trainer.render_frame(int(i)), scene.load_image(int(i)),
                                        scene.load_mask(int(i)) > 0) for i in frames]) for frames in (test, train[::4])]
    assert scores[1][0] >= scores[0][0] + 1.0, scores
    assert scores[1][1] >= scores[0][1] + 1.0, scores


def test_convergence_waits_for_the_last_growth_stage(small_scene):
    """A coarse grid's loss levels off at what it can hold: the convergence test must not end a run
    that still has a growth stage to go (lego-20 once stopped at 64^3 after 31 s of 10 minutes)."""
    trainer = _trainer(small_scene, init_from_points=False, max_steps=200, converge_window=20, converge_tol=10.0,
                       converge_tail=7, resolution_schedule=((0.0, 24), (0.5, 32)))  # any change counts as converged
    fit = trainer.fit()
    assert trainer.field.resolution == 32
    assert fit["converged_at"] == 140 and fit["steps"] == 147  # the stage began at step 100: two windows after it


def test_alpha_loss_keeps_background_colored_matter_out_of_new_views(data_dir, small_scene):
    """RGBA captures: matter the color of the background costs no photometric error where the training
    views see it against the background, so new views show it (lego-20 at 400 px: a white blob in front of
    the loader); the opacity-vs-alpha term of L_app makes it cost. lego-20 at 100x100, 600 steps: on the
    held-out views' transparent pixels mean opacity 0.0081 without the term, 0.0014 with it; mean
    |opacity - alpha| 0.020 vs 0.012; PSNR 24.19 vs 24.80."""
    from vitrina.datasets import load
    from vitrina.render.views import render_image

    scene = load(data_dir / "blender_lego_400").downscaled(4)
    train, test = scene.splits["train"][0:100:5], scene.splits["test"][::8]
    scores = {}
    for weight in (0.0, 1.0):
        config = TrainConfig(max_steps=600, rays_per_step=2048, resolution_schedule=((0.0, 48), (0.4, 64)),
                             alpha_weight=weight, log_every=10_000)
        trainer = Trainer(scene, config, train, log=lambda record: None)
        assert trainer.rays.alpha is not None and ("alpha loss: on" in trainer.notes) == (weight > 0)
        trainer.fit()
        stray, error, quality = [], [], []
        for i in test:
            out = render_image(trainer.field, scene.cameras, i, trainer.sample_step, trainer.occupancy,
                               trainer.background)
            alpha = scene.load_rgba(i)[..., 3]
            stray.append(out["opacity"][alpha == 0].mean())
            error.append(np.abs(out["opacity"] - alpha).mean())
            quality.append(psnr(out["rgb"], scene.load_image(i)))
        scores[weight] = float(np.mean(stray)), float(np.mean(error)), float(np.mean(quality))
    (stray_off, error_off, psnr_off), (stray_on, error_on, psnr_on) = scores[0.0], scores[1.0]
    assert stray_on < 0.004 < stray_off, scores
    assert error_on < 0.016 < error_off, scores
    assert psnr_on >= psnr_off + 0.2, scores
    # images without alpha (the synthetic capture is RGB): no alpha in the bank, and the log says so
    rgb_only = _trainer(small_scene)
    assert rgb_only.rays.alpha is None and "alpha loss: off (the images have no alpha)" in rgb_only.notes
