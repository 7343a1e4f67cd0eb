"""The optimisation loop for the static grid field.

Per step: a batch of random training rays is rendered by the fused kernel (occupancy-skipped samples,
early termination) and the loss of the paper, ``L = alpha * L_geo + beta * L_app + gamma * L_reg``,
is back-propagated through it:

- ``L_app``: the photometric error (MSE or L1), plus the error of the rendered opacity against the
  images' alpha when they have one (RGBA captures), each ray weighted by its pixel's semantic class
  (product 0.7, stand 0.2, background 0.1) when the scene has label maps;
- ``L_geo``: the rendered ray distance against the depth prior of :mod:`vitrina.priors` (sparse SfM
  points, confident; the Poisson surface through them, less so), in units of the scene box;
- ``L_reg``: total variation of density and colour (added to the gradient directly) and the binary
  entropy of each ray's opacity (against sparse-view fog).

alpha, beta, gamma follow the two phases of ``phases`` (geometry first, then appearance). The grid
grows coarse to fine on a schedule of the budget, the learning rate drops x0.9 ``lr_decays`` times
over it, the occupancy grid is re-derived from the density every few steps, and training stops early
when the loss has converged (then runs a short low-rate tail).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from dataclasses import field as dataclass_field

import numpy as np
import torch
import torch.nn.functional as F

from vitrina.datasets import BACKGROUND, PRODUCT, STAND, Scene
from vitrina.errors import VitrinaError
from vitrina.fields.background import EnvironmentMap
from vitrina.fields.grid import GridField, GridFieldConfig
from vitrina.fields.regularizers import add_tv_grad
from vitrina.priors import GeometryPriorConfig, build_geometry_prior, prior_depths
from vitrina.render import OccupancyGrid
from vitrina.render.sampling import ray_box
from vitrina.render.fused import GradientBuffers, render_rays_fused
from vitrina.render.views import render_image
from vitrina.train.rays import build_ray_bank


SEMANTIC_WEIGHTS = (0.1, 0.2, 0.7)  # the paper's L_app weights: background, stand, product
# a capture whose viewing axes all lie within this angle of their mean is forward-facing (LLFF's fern:
# 10 degrees; lego-20: 92, DTU-20: 60, the synth composition's room: 75)
FORWARD_FACING_DEGREES = 30.0


@dataclass
class TrainConfig:
    budget_minutes: float = 10.0  # wall-clock training time (data loading, logging and checkpoints not included)
    max_steps: int = 100_000  # the other budget; schedules run on whichever is used up first
    rays_per_step: int = 4096
    # (fraction of the budget, grid resolution): coarse-to-fine growth. A voxel is the box's longest side
    # / (R - 1): lego-20's box is 1.45 x 2.54 x 1.69 units, so at 160^3 a voxel spans 2.2 pixels of a test
    # view along its long axis and its renders match the truth blurred by a 0.6-pixel Gaussian (image
    # gradient energy 0.0050 vs 0.0097 unblurred). With the march step held at ~0.008 units (step_ratio
    # 0.6 below), 10 minutes each, one thread, two side by side, sh 1: lego-20 160^3 27.69 / 0.925 (9.4 k
    # steps), 192^3 27.79 / 0.927 twice (8.8 k, 9.1 k), 224^3 at step 0.7 27.74 / 0.926, 192^3 from 45 %
    # of the budget 27.76; DTU-20 25.25 / 0.952 -> 25.33 / 0.953 at 192^3
    resolution_schedule: tuple = ((0.0, 64), (0.15, 96), (0.35, 144), (0.55, 192))
    field: GridFieldConfig = field(default_factory=GridFieldConfig)
    # Adam on raw colour logits (lr) and raw density (density_lr). By measurement on lego-20, 1500 steps,
    # 4 test views, one thread: one lr for both, 0.1 with 22 decays (ending at 0.1 x lr): 21.16 dB;
    # 0.3 with 3 decays: 23.38 (train views 25.4: under-fitted). Density needs the larger steps: a
    # sharp surface is ~100 raw units deep at 160^3, colour logits a few. Density 1.0 with colour 0.3:
    # 24.05; colour 0.1: 24.52 (with the entropy below); 0.05: 24.46. Density 2.0+ fills the box with
    # faint fog at each growth stage (occupancy 0.9, 140+ samples a ray); 1.5: 24.64 but 18 % slower.
    # Later (entropy, sparse 192^3 grid), 10 minutes each, one thread, two side by side, density 1.0 vs
    # 1.5: lego-20 sh 1 27.79 / 0.927 (twice) vs 27.90 / 0.928 and 27.88 / 0.928 (8.2 k steps against
    # 8.8-9.1 k, occupancy 0.29 both); DTU-20 sh 1 25.33 vs 25.34; fern (NDC, RGB) 24.61 vs 24.76
    lr: float = 0.1
    # the paper's "x0.9 every 1000 steps", scaled to the budget: lr drops x lr_decay at lr_decays
    # evenly spaced points of it. 3 by measurement: at 5000 steps 25.06 dB with 3, 24.91 with 22
    lr_decay: float = 0.9
    lr_decays: int = 3
    # and over the last `anneal` fraction of the budget the rate falls exponentially to `anneal_to` x
    # itself: Adam's steps are ~lr per value whatever the gradient, so a high final rate leaves noise.
    # lego-20, 5000 steps (as for tv_* below): 25.06 dB without, 25.28 with 0.2; with TV 2e-4 / 2e-3,
    # 0.2: 26.12, 0.3: 26.09
    anneal: float = 0.2
    anneal_to: float = 0.1
    density_lr: float | None = 1.5  # None: lr
    # the colour grid's own rate (the environment map keeps lr). None: lr for RGB colour, lr / 4 for
    # view-dependent colour, whose four coefficients a channel otherwise chase each view's highlights.
    # 10 minutes each, one thread, two side by side: lego-20 sh 1 at 0.1: 27.47 / 0.920 and 27.42 / 0.920
    # (two pairs), 0.05: 27.66 / 0.924, 0.025: 27.69 / 0.925 (training views 32.6, 32.7, 32.7); DTU-20
    # sh 1, 0.1: 25.22 / 0.950, 0.025: 25.25 / 0.952. RGB lego at 1500 steps: 0.1 24.52, 0.05 24.46
    colour_lr: float | None = None
    # (start as a fraction of the budget, alpha, beta, gamma): geometry first, then appearance
    phases: tuple = ((0.0, 0.5, 0.4, 0.1), (0.4, 0.3, 0.6, 0.1))
    # "mse" or "l1". Measured (held-out PSNR, MSE vs L1): at equal steps, one thread, L1 wins around an
    # object (lego-20, 4000 steps, 25.49 vs 25.72 and 25.85; DTU-20, 3000 steps, 20.48 vs 20.91; synth
    # watch, 2500 steps, 24.46 vs 27.88) and loses on fern (3000 steps, 23.70 vs 22.81); but its steps
    # are slower (more samples a ray), and at the 10-minute budget DTU-20 ends at 22.00 with MSE (12.3 k
    # steps) vs 21.69 with L1 (9.5 k); lego-20 26.51 with MSE (17.6 k) vs 26.94 with L1 (12.7 k), and with
    # the alpha term below 26.89 with MSE (15.6 k) vs 26.76 with L1 (17.9 k). MSE stays
    appearance_loss: str = "mse"
    # weights of L_app per class (background, stand, product), e.g. SEMANTIC_WEIGHTS; None: uniform.
    # Uniform by measurement (issue 5): DTU-20, product-region PSNR after 3000 steps 18.67 uniform vs
    # 15.35 with the paper's 0.1 / 0.2 / 0.7 (2-minute budget: 18.92 vs 17.48); synth +0.6 to +1.0 dB
    # for the weights. A background weighted 0.1 is fitted loosely, and what explains it badly floats in
    # front of the product in new views.
    semantic_weights: tuple | None = None
    # RGBA captures: L_app also holds alpha_weight x the error (MSE or L1, as appearance_loss) of each
    # ray's opacity against its pixel's alpha. Without it, matter the colour of the background costs
    # nothing where the training views see it against the background and nothing where they see it
    # hidden behind the object, and new views show it (lego-20: a white blob in front of the loader in
    # the front views, 19.6 dB on test frame 148). lego-20, 4000 steps, one thread, 9 test views: 24.71 dB
    # without; 25.81 at 0.5, 25.82 at 1.0 (training views 29.72, 29.85, 29.83); added outside beta instead,
    # 0.1: 25.81, 0.5: 25.84, 2.0: 25.70. 10 minutes, all 25 test frames: 26.51 -> 26.89 / SSIM 0.915
    alpha_weight: float = 1.0
    # L_reg = tv_density * TV(density) + tv_colour * TV(colour), on tv_voxels random voxels per step (in
    # blocks of 16 along z, fields.regularizers: lego-20, 4000 steps, one thread, 344 -> 300 s, 25.82 -> 25.88 dB).
    # lego-20, 5000 steps, 4 test views, one thread, with anneal 0.2: 26.12 dB at 2e-4 / 2e-3, 26.35 at
    # 6e-5 / 6e-4, 26.12 at 2e-5 / 2e-4 (train views 28.4, 29.4, 29.7: less smoothing fits them better,
    # and below 6e-5 it stops helping the held-out ones); without the anneal, 6e-4 / 6e-3: 25.06
    tv_density: float = 6e-5
    # None: 6e-4 for RGB colour, 6e-3 for view-dependent colour (sh_degree 1: four times the channels to
    # fit the training views' highlights with). DTU-20 sh 1, 3000 steps, one thread: 22.41 dB at 6e-4,
    # 22.74 at 2e-3, 22.91 at 6e-3 (training views 28.57, 28.58, 28.20)
    tv_colour: float | None = None
    tv_voxels: int = 20_000
    # + opacity_entropy * the mean binary entropy of the rays' opacities: a ray should end on a surface
    # or pass through to the background, not in a fog. lego-20, 1500 steps, density lr 1.0: 0 -> 24.05 dB,
    # 39.7 samples a ray, 162 CPU s; 0.1 -> 24.08, 26.5, 120 s; 0.3 -> 22.61, 23.1, 103 s.
    # None: 0.05 for an object whose surroundings are left to the background (10 minutes each, one thread,
    # side by side, against 0.1: DTU-20 sh 1 24.74 -> 25.06 dB, both 5007 steps; 0.2: 24.04; lego-20 RGB
    # 26.68 -> 26.76, sh 1 27.11 -> 27.28), 0 when the field's box holds
    # everything the cameras see (box="points", or a forward-facing capture): there nearly every ray ends
    # on a surface, and the entropy's barrier at opacity 0.5 keeps empty what the init left empty. By
    # measurement (one thread each): DTU-20, 3 minutes, 21.38 dB with 0.1 vs 19.67 without; fern, 3
    # minutes, 17.02 vs 22.32; the synth composition's room (box="points"), 5 minutes, 26.68 vs 28.60.
    # Also 0 without the init from points: from an empty grid every ray starts near opacity 0, where the
    # entropy holds it (DTU-20 without priors, 3 minutes: 6.78 dB, 1 % of the box occupied, the
    # environment map explaining everything, vs 18.19 without the entropy; starting it at 20 % or 40 %
    # of the budget instead: 18.24, 17.95)
    opacity_entropy: float | None = None
    # + distortion * the mean over rays of Mip-NeRF 360's distortion (sum_ij w_i w_j |t_i - t_j| +
    # sum_i w_i^2 delta / 3, in units of the box's extent): a ray's weight gathered at one depth, not
    # spread into fog in front of and behind the surface. None: 0.1 for an object captured from around
    # it in front of an environment map (a real capture), else 0. Measured at equal steps, one thread:
    # DTU-20 (sh 1, 3000 steps) 22.07 dB without, 22.38 at 0.1, 22.03 at 0.3, with 48 / 39 / 32 samples a
    # ray; at 10 minutes 24.09 (5.6 k steps) -> 24.73 / SSIM 0.944 (7.6 k). lego-20 (constant
    # background, 4000 steps) 26.22 without, 26.16 at 0.1, 25.72 at 1.0; fern (forward-facing, 3000
    # steps) 23.60 without, 22.70 at 0.1
    distortion: float | None = None
    # a forward-facing capture's field in NDC (vitrina.render.ndc: the reference camera's frustum from
    # its near plane to infinity as a cube, so a voxel covers about as many pixels at every depth), with
    # box "scene", grown by ndc_resolution_schedule and marched at ndc_step_ratio instead. fern, 3000
    # steps, one thread: 23.60 dB in world space (99 % of the box occupied, 151 samples a ray, training
    # views 24.83, 1258 s) vs NDC up to 160^3 24.16 (41 %, 107, 25.14); up to 256^3 24.45 at step 0.5
    # (162 samples, 1145 s), 24.61 at step 1.0 (91 samples, 755 s; training views 26.05): the grid's x
    # and y are the image's, and 160 voxels across 504 pixels blur it
    ndc: bool = True
    ndc_resolution_schedule: tuple = ((0.0, 64), (0.15, 128), (0.35, 192), (0.55, 256))
    ndc_step_ratio: float = 1.0
    # ray-marching step, in voxels of the current grid. 1.0 (NDC's) loses in world space at equal steps,
    # one thread: lego-20, 4000 steps, 26.22 dB (358 s) vs 26.09 (279 s); DTU-20 sh 1, 3000 steps, 22.41
    # (541 s) vs 21.90 (425 s): a fifth faster, not enough to buy the loss back. 0.6 with the 192^3 end
    # above: the world step of 0.5 x a 160^3 voxel (more samples a ray cost steps: 0.35 loses 0.1 dB)
    step_ratio: float = 0.6
    occupancy_resolution: int = 64
    occupancy_every: int = 100  # steps between occupancy updates
    occupancy_warmup: int = 300  # first update: density needs time to grow where the images need it
    occupancy_alpha: float = 1e-3  # a cell whose largest per-step alpha is below this is empty
    early_stop: float = 1e-3  # transmittance below which a ray stops
    log_every: int = 100
    # "constant": the scene's background colour (RGBA datasets); "envmap": a learned environment map
    # (real captures); "auto": constant for Blender / D-NeRF style data, envmap otherwise
    background: str = "auto"
    envmap_height: int = 64
    # the field's box. "scene": the scene box scaled about its centre by box_scale; "points": the box
    # around the sparse points (0.5th-99.5th percentile, grown by box_margin of its size each side) and
    # the scene box, for a capture whose surroundings are part of the scene: a room the product will be
    # composed into. Measured on the synth composition's room (3 minutes, scored from the clip's cameras
    # outside the product): 18.59 dB with "scene" (walls and floor left to the environment map, which is
    # at infinity and smears them) vs 27.13 with "points"
    box: str = "scene"
    # real captures have a stand and a table reaching out of the product box, which an environment map
    # at infinity cannot explain (None: 1.0 with a constant background or a forward-facing capture, 1.5
    # with an environment map otherwise; measured on synth: +1.6 dB). A forward-facing capture's scene box
    # already spans its points from the nearest to the far wall, and 1.5 x it reaches back to the cameras,
    # where fog in front of one camera explains its view alone (fern, 3 minutes, without the entropy:
    # 22.32 dB at 1.5, 23.06 at 1.0)
    box_scale: float | None = None
    box_margin: float = 0.02
    # geometric initialisation from the scene's sparse points: outlier filter + Poisson surface ->
    # dense points (geometry_prior); cells within `init_radius` cells of a point start occupied, denser
    # and with the point's colour, the rest start empty (off when the scene has no points)
    init_from_points: bool = True
    # where the sparse points come from: "auto" = the scene's own, else triangulated on the training
    # views with the poses held fixed (known-pose datasets); "scene"; "triangulate" (always)
    points: str = "auto"
    geometry_prior: bool = True  # densify the points by Poisson (False: the sparse points alone)
    prior: GeometryPriorConfig = dataclass_field(default_factory=GeometryPriorConfig)
    # L_geo (needs the geometry prior). Off by measurement: lego-20 after 1000 steps, held-out PSNR
    # 20.38 without it, 18.40 with the SfM points' depth (the 280 points a white-background lego
    # gives are ~0.03 units off, a quantisation step of its depth, and too few to shape a surface)
    depth_prior: bool = False
    # L_geo weight of the Poisson surface's depth (the SfM points' own depth: 1). 0 by measurement:
    # lego-20, 400 steps, held-out PSNR 18.55 without L_geo, 18.29 with the points' depth, 16.06 with
    # the surface's at 0.2 too (280 points give a blob with ~0.1 units median depth error)
    surface_confidence: float = 0.0
    # rays with a depth target are few (lego-20: 2.6k of 3.2M): each step renders this many of them
    # besides the photometric batch, so L_geo is a mean over enough rays to be stable
    depth_rays_per_step: int = 512
    # convergence: stop when the mean loss of the last `converge_window` steps differs from the
    # window before by less than `converge_tol` (relative), then train `converge_tail` more steps at
    # a tenth of the learning rate. Tested only at the last growth stage: a coarse grid's loss levels
    # off at what it can hold (lego-20 "converged" at 64^3 after 2000 steps, 31 s of a 10-minute
    # budget, and ended at 23.0 dB)
    converge_window: int = 500
    converge_tol: float = 1e-5
    converge_tail: int = 200
    init_radius: int = 2
    # raw density added around the points: softplus(6 - 4) ~ 2.1 / unit, opaque over a few voxels, so the
    # first render already shows the object (lego-20 step-0 MSE 0.046 vs 0.114 uninitialised; 0.105 at 2.0)
    init_density: float = 6.0
    shrink_box: bool = True  # at each growth stage, fit the box to the occupied cells
    shrink_margin: int = 2  # cells of margin around them
    # at each growth stage once occupancy is known, allocate only the grid vertices within
    # `sparse_margin` occupancy cells of an occupied one (the rest share one constant empty vertex):
    # Adam, the gradient buffers and TV then cost what the surface's neighbourhood costs, not R^3.
    # lego-20 grown to 160^3 after 1500 steps: 40 % of the vertices, median step 118.5 vs 135 ms (one
    # thread), the growth itself 2.5 vs 11.6 s. (A shell of 1 voxel around the vertices whose alpha
    # passes occupancy_alpha allocates 24 %, but its steps took 165 ms; not pursued.)
    sparse: bool = True
    sparse_margin: int = 1
    sparse_max_fraction: float = 0.7  # above this fraction allocated the grid stays dense (fern: 99 %)
    seed: int = 0


class Trainer:
    def __init__(self, scene: Scene, config: TrainConfig, train_frames=None, log=print):
        self.scene, self.config, self.log = scene, config, log
        self.train_frames = np.asarray(train_frames if train_frames is not None else scene.splits["train"])
        self.generator = torch.Generator().manual_seed(config.seed)
        torch.manual_seed(config.seed)
        kind = config.background
        if kind == "auto":
            kind = "constant" if scene.format in ("blender", "dnerf", "dnerf-npz") else "envmap"
        self.envmap = EnvironmentMap(config.envmap_height) if kind == "envmap" else None
        self.notes: list[str] = []  # what the priors did, for the log
        spread = scene.cameras[self.train_frames].view_spread_degrees()
        self.forward_facing = spread < FORWARD_FACING_DEGREES
        if self.forward_facing:
            self.notes.append(f"forward-facing capture (view axes within {spread:.0f} degrees of their mean)")
        points, colors = self._sparse_points()
        self.ndc = None
        if self.forward_facing and config.ndc and config.box == "scene":
            points, colors = self._setup_ndc(points, colors)
            self.box = self._ndc_box()
        else:
            self.box = self._field_box(points)
        self.background = torch.as_tensor(scene.background, dtype=torch.float32)
        weights = dict(zip((BACKGROUND, STAND, PRODUCT), config.semantic_weights)) if config.semantic_weights else None
        self.rays = build_ray_bank(scene, self.train_frames, weights)
        # the growth and the marching step (NDC has its own: see TrainConfig.ndc)
        self.schedule = config.ndc_resolution_schedule if self.ndc is not None else config.resolution_schedule
        self.step_ratio = config.ndc_step_ratio if self.ndc is not None else config.step_ratio
        first_res = self.schedule[0][1]
        self.field = GridField(config.field, self.box, resolution=first_res)
        self.field.ndc = self.ndc
        self.occupancy = OccupancyGrid(self.box, config.occupancy_resolution)
        self.extent = float((self.box[1] - self.box[0]).max())  # scene units per unit of L_geo
        self.notes.append("semantic weights: " + ("per class from the label maps" if self.rays.weight is not None
                          else "off (no label maps)" if config.semantic_weights else "off"))
        self.notes.append("alpha loss: " + ("off" if config.alpha_weight <= 0 else "on" if self.rays.alpha is not None
                          else "off (the images have no alpha)"))
        self.prior = None
        self.initialised_from_points = False
        points = None if points is None else np.asarray(points, dtype=np.float32)
        has_points = points is not None and len(points) > 0
        if not (config.init_from_points or (config.geometry_prior and config.depth_prior)):
            self.notes.append("geometric init and depth prior: off")
        elif not has_points:
            self.notes.append("geometric init and depth prior: off (the scene has no sparse points)")
        if has_points:  # only what the field can represent: points outside its box would pull density
            inside = ((points >= self.box[0].numpy()) & (points <= self.box[1].numpy())).all(-1)
            points, colors = points[inside], None if colors is None else colors[inside]
        if has_points and config.geometry_prior and (config.init_from_points or config.depth_prior):
            self.prior = build_geometry_prior(points, colors, config.prior)
            self.notes.append(f"geometry prior: {self.prior.summary()}" if self.prior else
                              f"geometry prior: off (no surface from {len(points)} points)")
        if has_points and config.init_from_points:
            if self.prior is not None:
                points, colors = self.prior.dense_points, self.prior.dense_colors
            self.initialised_from_points = self.init_from_points(points, colors)
            self.notes.append(f"init from {'dense' if self.prior is not None else 'sparse'} points: "
                              f"{'on' if self.initialised_from_points else 'off (fewer than 50 inside the box)'}")
        if self.prior is not None and config.depth_prior:
            if self.ndc is not None:
                self.notes.append("depth prior: off (the field is in NDC)")
            else:
                self._add_depth_prior()
        self.opacity_entropy = config.opacity_entropy if config.opacity_entropy is not None else self._auto_opacity_entropy()
        self.distortion = config.distortion if config.distortion is not None else self._auto_distortion()
        self.tv_colour = self._colour_setting("colour TV", config.tv_colour, 6e-4, 6e-3)
        self.colour_lr = self._colour_setting("colour learning rate", config.colour_lr, config.lr, 0.25 * config.lr)
        self.optimizer = self._make_optimizer()
        self.gradient_buffers = GradientBuffers()
        self.step = 0
        self.elapsed = 0.0  # training seconds so far (survives a resume)
        self.stage = 1  # index of the next self.schedule entry
        self.history: list[dict] = []
        self.initial_loss: float | None = None
        self.losses: list[float] = []  # total loss per step, for the convergence test
        self.tail_end: int | None = None  # set when converged: the step at which training stops

    @torch.no_grad()
    def init_from_points(self, points, colors=None) -> bool:
        """Start occupied (and denser) only near ``points (P, 3)`` inside the box, with their colours
        (``colors (P, 3)`` uint8, optional). Returns False, and changes nothing, when fewer than 50
        points fall inside it."""
        pts = torch.as_tensor(np.asarray(points), dtype=torch.float32)
        rel = (pts - self.box[0]) / (self.box[1] - self.box[0])
        inside = ((rel >= 0) & (rel < 1)).all(-1)
        if int(inside.sum()) < 50:
            return False
        rel = rel[inside]
        g, r, k = self.occupancy.resolution, self.field.resolution, 2 * self.config.init_radius + 1
        idx = (rel * g).long()
        flat = (idx[:, 0] * g + idx[:, 1]) * g + idx[:, 2]
        count = torch.zeros(g ** 3).index_add_(0, flat, torch.ones(len(flat))).view(1, 1, g, g, g)
        near = F.max_pool3d((count > 0).float(), k, 1, self.config.init_radius)[0, 0]
        self.occupancy = OccupancyGrid(self.box, g, near > 0)
        # the same neighbourhood at field resolution raises the initial density there
        vertex = F.interpolate(near[None, None], size=(r, r, r), mode="trilinear", align_corners=True)[0, 0]
        self.field.density += self.config.init_density * vertex.reshape(-1, 1)
        if colors is not None:
            # mean colour of the points in each neighbourhood, as the logit the field stores
            rgb = torch.as_tensor(np.asarray(colors), dtype=torch.float32)[inside] / 255.0
            sums = torch.zeros(g ** 3, 3).index_add_(0, flat, rgb).T.reshape(1, 3, g, g, g)
            sums, count = (F.avg_pool3d(x, k, 1, self.config.init_radius) for x in (sums, count))
            mean = (sums / count.clamp(min=1e-6)).clamp(0.02, 0.98)
            logit = F.interpolate(torch.log(mean / (1 - mean)), size=(r, r, r), mode="trilinear", align_corners=True)
            known = F.interpolate((count > 0).float(), size=(r, r, r), mode="trilinear", align_corners=True) > 0.5
            dc = (self.config.field.sh_degree + 1) ** 2  # channel-major coefficients: DC of channel c at c * dc
            for c in range(3):
                column = self.field.colour[:, c * dc]
                column[known.reshape(-1)] = logit[0, c].reshape(-1)[known.reshape(-1)]
        return True

    def _colour_setting(self, name: str, configured: float | None, rgb: float, view_dependent: float) -> float:
        """``configured``, or when None the default for the field's colour (see :class:`TrainConfig`);
        the log says which."""
        if configured is not None:
            value, why = configured, ""
        elif self.config.field.sh_degree > 0:
            value, why = view_dependent, " (view-dependent colour)"
        else:
            value, why = rgb, ""
        self.notes.append(f"{name}: {value:g}{why}")
        return value

    def _auto_opacity_entropy(self) -> float:
        """``opacity_entropy=None``: 0.05, or 0 where it is off by measurement (see :class:`TrainConfig`)."""
        return self._on_unless("opacity entropy", 0.05, [("forward-facing capture", self.forward_facing),
                                                         ("the box holds the whole scene", self.config.box == "points"),
                                                         ("no initial surface", not self.initialised_from_points)])

    def _auto_distortion(self) -> float:
        """``distortion=None``: 0.1 for an object in front of an environment map, 0 elsewhere (see
        :class:`TrainConfig`)."""
        return self._on_unless("distortion", 0.1, [("constant background", self.envmap is None),
                                                   ("forward-facing capture", self.forward_facing),
                                                   ("the box holds the whole scene", self.config.box == "points")])

    def _on_unless(self, name: str, value: float, reasons: list[tuple[str, bool]]) -> float:
        """``value``, or 0 for the first of ``reasons`` (why, applies) that applies; the log says which."""
        why = next((why for why, applies in reasons if applies), None)
        self.notes.append(f"{name}: on" if why is None else f"{name}: off ({why})")
        return value if why is None else 0.0

    def _setup_ndc(self, points, colors):
        """A forward-facing capture's field in NDC (vitrina.render.ndc): the near plane at 3/4 of the
        nearest sparse points' distance (their 1st percentile; NeRF's LLFF loader puts it at 3/4 of the
        nearest bound), or of the scene box's nearest corner in front without points. Returns the
        points (and their colours) that lie beyond the near plane, the points in NDC."""
        from vitrina.render.ndc import NDC

        cams = self.scene.cameras[self.train_frames]
        probe = NDC.for_cameras(cams, 1.0)
        if points is not None and len(points):
            depth = probe.depths(torch.as_tensor(np.asarray(points), dtype=torch.float32))
            depth = depth[depth > 0]
            nearest = float(torch.quantile(depth, 0.01)) if len(depth) else None
        else:
            corners = torch.as_tensor(np.array(np.meshgrid(*self.scene.scene_box.T)).reshape(3, -1).T, dtype=torch.float32)
            depth = probe.depths(corners)
            nearest = float(depth[depth > 0].min()) if (depth > 0).any() else None
        if nearest is None:
            raise VitrinaError("this forward-facing capture has no points (nor scene box) in front of its "
                               "cameras to place the NDC near plane: train it with --no-ndc")
        self.ndc = replace(probe, near=0.75 * nearest)
        self.notes.append(f"field in NDC (forward-facing): near plane {self.ndc.near:.3g} in front of the mean camera")
        if points is None:
            return None, None
        pts = torch.as_tensor(np.asarray(points), dtype=torch.float32)
        beyond = self.ndc.depths(pts) > self.ndc.near
        return self.ndc.points(pts[beyond]).numpy(), None if colors is None else np.asarray(colors)[beyond.numpy()]

    def _ndc_box(self) -> torch.Tensor:
        """x, y: what the training rays cross between the near plane and infinity (z from -1 to 1)."""
        from vitrina.render.views import camera_rays

        ends = []
        for i in self.train_frames[:: max(1, len(self.train_frames) // 4)]:
            origins, dirs, _ = camera_rays(self.scene.cameras, int(i))
            on, dn = self.ndc.rays(origins[::97], dirs[::97])
            ends += [on[:, :2], (on + ((1 - on[:, 2:]) / dn[:, 2:].clamp(min=1e-6)) * dn)[:, :2]]
        xy = torch.cat(ends)
        lo, hi = xy.min(0).values.clamp(min=-2), xy.max(0).values.clamp(max=2)
        return torch.tensor([[lo[0], lo[1], -1.0], [hi[0], hi[1], 1.0]])

    def _field_box(self, points) -> torch.Tensor:
        """The field's ``(2, 3)`` box for ``config.box`` (see :class:`TrainConfig`)."""
        cfg = self.config
        box = torch.as_tensor(self.scene.scene_box, dtype=torch.float32)
        if cfg.box == "scene":
            scale = cfg.box_scale if cfg.box_scale is not None else \
                (1.5 if self.envmap is not None and not self.forward_facing else 1.0)
            centre, half = box.mean(0), 0.5 * (box[1] - box[0]) * scale
            return torch.stack([centre - half, centre + half])
        if cfg.box != "points":
            raise VitrinaError(f"unknown field box {cfg.box!r}: use scene or points")
        if points is None or len(points) < 50:
            raise VitrinaError("--box points needs the scene's sparse points (50 or more); "
                               "this capture has none: use the default --box scene")
        lo, hi = np.percentile(np.asarray(points, np.float64), [0.5, 99.5], axis=0)
        margin = cfg.box_margin * (hi - lo)
        lo = np.minimum(lo - margin, box[0].numpy())
        hi = np.maximum(hi + margin, box[1].numpy())
        self.notes.append(f"field box: around the sparse points, {np.round(lo, 2).tolist()} to {np.round(hi, 2).tolist()}")
        return torch.as_tensor(np.stack([lo, hi]), dtype=torch.float32)

    def _sparse_points(self):
        """``(points (P, 3), colors (P, 3) uint8)`` for the priors and ``box="points"``, or ``(None, None)``."""
        cfg, scene = self.config, self.scene
        if not (cfg.init_from_points or (cfg.geometry_prior and cfg.depth_prior) or cfg.box == "points"):
            return None, None
        if cfg.points == "scene" or (cfg.points == "auto" and scene.points is not None and len(scene.points)):
            return scene.points, scene.point_colors
        if cfg.points not in ("auto", "triangulate"):
            raise ValueError(f"points must be auto, scene or triangulate, not {cfg.points!r}")
        from vitrina.capture import CaptureError, triangulate_known_poses  # capture imports pycolmap

        try:
            sparse = triangulate_known_poses(scene.subset(self.train_frames))
        except CaptureError as error:
            self.notes.append(f"sparse points: none ({error})")
            return None, None
        self.notes.append(f"sparse points: {len(sparse.points)} triangulated on the {len(self.train_frames)} "
                          f"training views with the poses fixed")
        return sparse.points, sparse.point_colors

    def _drop_unreachable_depth(self) -> None:
        """A depth target that the ray cannot reach inside the (possibly shrunk) box would only pull
        density onto the box's faces: its confidence becomes 0."""
        t_near, t_far = ray_box(self.rays.origins, self.rays.dirs, self.box)
        d = self.rays.depth
        self.rays.depth_confidence[(d < t_near) | (d > t_far)] = 0.0
        self.depth_rays = (self.rays.depth_confidence > 0).nonzero()[:, 0]  # (K,) indices into the bank

    def _add_depth_prior(self) -> None:
        """Per training ray: the prior's distance along the ray and its confidence (``rays.depth``)."""
        cams, frames = self.scene.cameras, self.train_frames
        if len({(int(cams.height[i]), int(cams.width[i])) for i in frames}) > 1:
            self.notes.append("depth prior: off (training views of different sizes)")
            return
        tolerance = self.config.prior.visibility_tolerance * self.extent
        points, surface = (torch.from_numpy(d.reshape(-1)) for d in prior_depths(self.prior, cams, frames, tolerance))
        confident = points > 0
        distance = torch.where(confident, points, surface) / self.rays.z_scale  # z-depth -> ray distance
        confidence = torch.where(confident, 1.0, torch.where(surface > 0, self.config.surface_confidence, 0.0))
        self.rays.depth, self.rays.depth_confidence = distance, confidence.float()
        self._drop_unreachable_depth()
        confident &= self.rays.depth_confidence > 0
        confidence = self.rays.depth_confidence
        self.notes.append(f"depth prior: {int(confident.sum())} rays from points, "
                          f"{int(((confidence > 0) & ~confident).sum())} from the surface")

    @torch.no_grad()
    def grow(self, resolution: int) -> None:
        """Next coarse-to-fine stage: shrink the box to the occupied cells (plus a margin of
        ``shrink_margin`` cells) once occupancy is known, and resample the grid finer inside it."""
        box = self.field.box.clone()
        occupancy_known = self.step >= self.config.occupancy_warmup and bool(self.occupancy.occupied.any())
        if self.config.shrink_box and occupancy_known:
            cells = self.occupancy.occupied.nonzero()
            g, m = self.occupancy.resolution, self.config.shrink_margin
            lo = (cells.min(0).values - m).clamp(min=0).float() / g
            hi = (cells.max(0).values + 1 + m).clamp(max=g).float() / g
            size = self.occupancy.box[1] - self.occupancy.box[0]
            box = torch.stack([self.occupancy.box[0] + lo * size, self.occupancy.box[0] + hi * size])
        moments = {name: self.optimizer.state.get(getattr(self.field, name), {}) for name in ("density", "colour")}
        envmap_state = {p: self.optimizer.state[p] for p in self.envmap.parameters()} if self.envmap else {}
        keep = self._vertices_near_occupied(box, resolution) if self.config.sparse and occupancy_known else None
        if keep is not None and float(keep.float().mean()) > self.config.sparse_max_fraction:
            keep = None  # nearly everything is allocated: the index would cost a gather and save nothing
        carry = self.field.resample(box, resolution, keep)
        self.box = self.field.box.clone()
        if self.rays.depth is not None:
            self._drop_unreachable_depth()
        old = self.occupancy
        self.occupancy = OccupancyGrid(self.box, old.resolution)
        centres = self.occupancy.cell_centers()
        self.occupancy.occupied = old.lookup(centres).view(self.occupancy.occupied.shape)
        self.optimizer = self._make_optimizer()
        # Adam's moments move with the grid: a fresh optimiser's first steps are ~lr on every touched
        # voxel whatever its gradient, which undid each stage's start (lego-20: train PSNR 22.6 -> 12.3)
        for name, state in moments.items():
            if state:
                self.optimizer.state[getattr(self.field, name)] = {
                    "step": state["step"].clone(), "exp_avg": carry(state["exp_avg"]),
                    "exp_avg_sq": carry(state["exp_avg_sq"]).clamp_(min=0.0)}
        self.optimizer.state.update(envmap_state)

    def _vertices_near_occupied(self, box: torch.Tensor, resolution: int) -> torch.Tensor:
        """``(resolution^3,)`` bool: the vertices of a ``resolution^3`` grid over ``box`` that lie within
        ``sparse_margin`` cells of an occupied cell of the current occupancy grid (outside it: none)."""
        occ, m = self.occupancy, self.config.sparse_margin
        near = F.max_pool3d(occ.occupied[None, None].float(), 2 * m + 1, 1, m)[0, 0] > 0
        g = occ.resolution
        ticks = torch.linspace(0, 1, resolution)
        # per axis: the cell (or -1 outside the occupancy box) of each vertex coordinate
        cells = []
        for axis in range(3):
            world = box[0, axis] + ticks * (box[1, axis] - box[0, axis])
            rel = (world - occ.box[0, axis]) / (occ.box[1, axis] - occ.box[0, axis])
            cell = (rel * g).floor().long().clamp(0, g - 1)
            cells.append(torch.where((rel >= 0) & (rel <= 1), cell, -1))
        cx, cy, cz = cells
        inside = (cx[:, None, None] >= 0) & (cy[None, :, None] >= 0) & (cz[None, None, :] >= 0)
        keep = near[cx.clamp(min=0)][:, cy.clamp(min=0)][:, :, cz.clamp(min=0)] & inside
        return keep.reshape(-1)

    def _make_optimizer(self):
        cfg = self.config
        density_scale = 1.0 if cfg.density_lr is None else cfg.density_lr / cfg.lr
        groups = [{"params": [self.field.density], "lr_scale": density_scale},
                  {"params": [self.field.colour], "lr_scale": self.colour_lr / cfg.lr}]
        if self.envmap:
            groups.append({"params": list(self.envmap.parameters()), "lr_scale": 1.0})
        return torch.optim.Adam(groups, lr=cfg.lr, betas=(0.9, 0.99), fused=True)

    def background_for(self, dirs: torch.Tensor) -> torch.Tensor:
        """``(3,)`` constant or ``(N, 3)`` per ray from the environment map."""
        return self.envmap(dirs) if self.envmap is not None else self.background

    @property
    def sample_step(self) -> float:
        return self.field.voxel_size * self.step_ratio

    @torch.no_grad()
    def update_occupancy(self) -> None:
        """Occupied cells: the largest per-step alpha of the density grid inside them (dilated by one
        cell so that surfaces growing across a cell border are not cut off)."""
        g = self.occupancy.resolution
        alpha = 1.0 - torch.exp(-self.field.dense_density() * self.sample_step)
        pooled = F.adaptive_max_pool3d(alpha[None, None], g)
        occupied = F.max_pool3d((pooled > self.config.occupancy_alpha).float(), 3, 1, 1)[0, 0] > 0
        self.occupancy = OccupancyGrid(self.box, g, occupied)

    def fit(self, on_log=None, on_checkpoint=None, checkpoint_every: int = 0) -> dict:
        """Train until the time or step budget is used up.

        ``on_log(record)`` gets every log record; ``on_checkpoint(trainer)`` is called every
        ``checkpoint_every`` steps and, if the run is interrupted (Ctrl-C), once more before the
        ``KeyboardInterrupt`` propagates, so no more than a few seconds of work are ever lost.
        """
        cfg = self.config
        budget = cfg.budget_minutes * 60.0
        start = time.perf_counter() - self.elapsed
        try:
            while True:
                self.elapsed = time.perf_counter() - start
                # schedules follow whichever budget, time or steps, runs out first
                progress = max(self.elapsed / budget, self.step / cfg.max_steps)
                if progress >= 1.0:
                    break
                if self.tail_end is not None and self.step >= self.tail_end:
                    break
                while self.stage < len(self.schedule) and progress >= self.schedule[self.stage][0]:
                    self.grow(self.schedule[self.stage][1])
                    self.stage += 1
                record = self._train_step(self.learning_rate(progress), progress)
                self._check_convergence(record["loss"])
                if self.step % cfg.log_every == 0:
                    record |= {"step": self.step, "time": round(time.perf_counter() - start, 2), "progress": progress,
                               "converged": self.tail_end is not None}
                    self.history.append(record)
                    paused = time.perf_counter()  # callbacks (logging, probes, checkpoints) are not training time
                    self.log(record)
                    if on_log:
                        on_log(record)
                    start += time.perf_counter() - paused
                if on_checkpoint and checkpoint_every and self.step % checkpoint_every == 0:
                    paused = time.perf_counter()
                    on_checkpoint(self)
                    start += time.perf_counter() - paused
        except KeyboardInterrupt:
            self.elapsed = time.perf_counter() - start
            if on_checkpoint:
                on_checkpoint(self)
            raise
        self.update_occupancy()
        if on_checkpoint:
            on_checkpoint(self)
        return {"steps": self.step, "seconds": self.elapsed,
                "converged_at": None if self.tail_end is None else self.tail_end - self.config.converge_tail}

    def learning_rate(self, progress: float) -> float:
        cfg = self.config
        lr = cfg.lr * cfg.lr_decay ** math.floor(progress * cfg.lr_decays)
        if cfg.anneal > 0 and progress > 1.0 - cfg.anneal:
            lr *= cfg.anneal_to ** ((progress - (1.0 - cfg.anneal)) / cfg.anneal)
        return lr * 0.1 if self.tail_end is not None else lr

    def loss_weights(self, progress: float) -> tuple[float, float, float]:
        """``(alpha, beta, gamma)`` of the phase that ``progress`` (fraction of the budget) is in."""
        current = self.config.phases[0]
        for phase in self.config.phases:
            if progress >= phase[0]:
                current = phase
        return tuple(current[1:])

    def _check_convergence(self, loss: float) -> None:
        """The paper's test: the mean loss over a window changed by < converge_tol (relative)."""
        cfg, w = self.config, self.config.converge_window
        if self.stage < len(self.schedule):  # the grid will grow: its loss is not final
            self.losses.clear()
            return
        self.losses.append(loss)
        if self.tail_end is not None or w <= 0 or len(self.losses) < 2 * w or self.step % w:
            return
        last, before = np.mean(self.losses[-w:]), np.mean(self.losses[-2 * w:-w])
        if abs(last - before) <= cfg.converge_tol * abs(before):
            self.tail_end = self.step + cfg.converge_tail
        del self.losses[:-w]

    def _train_step(self, lr: float, progress: float = 0.0) -> dict:
        cfg, rays = self.config, self.rays
        alpha, beta, gamma = self.loss_weights(progress)
        self._set_learning_rate(lr)
        idx = rays.indices(cfg.rays_per_step, self.generator)
        depth_idx = None
        if rays.depth is not None and alpha > 0 and cfg.depth_rays_per_step > 0:
            with_depth = self.depth_rays
            if len(with_depth):
                pick = torch.randint(0, len(with_depth), (cfg.depth_rays_per_step,), generator=self.generator)
                depth_idx = with_depth[pick]
        n = len(idx)
        both = idx if depth_idx is None else torch.cat([idx, depth_idx])
        origins, dirs, target = rays.origins[both], rays.dirs[both], rays.rgb[idx]
        out = render_rays_fused(self.field, origins, dirs, self.sample_step, self.occupancy,
                                self.background_for(dirs), jitter=True, early_stop=cfg.early_stop,
                                gradient_buffers=self.gradient_buffers)
        err = out["rgb"][:n] - target
        mse = err.detach().pow(2).mean().item()
        error = (lambda e: e.pow(2)) if cfg.appearance_loss == "mse" else (lambda e: e.abs())
        per_ray = error(err).mean(-1)
        if rays.alpha is not None and cfg.alpha_weight > 0:
            per_ray = per_ray + cfg.alpha_weight * error(out["opacity"][:n] - rays.alpha[idx])
        if rays.weight is not None:
            w = rays.weight[idx]
            appearance = (w * per_ray).sum() / w.sum().clamp(min=1e-8)
        else:
            appearance = per_ray.mean()
        loss = beta * appearance + gamma * self._opacity_entropy(out["opacity"])
        if self.distortion > 0:
            loss = loss + gamma * self.distortion * out["distortion"][:n].mean() / self.extent
        geometry = 0.0
        if depth_idx is not None:
            c = rays.depth_confidence[depth_idx]
            # rendered distance (opacity-weighted, so an empty ray is pulled to the surface too)
            geo = (c * (out["depth"][n:] - rays.depth[depth_idx]).abs()).sum() / c.sum() / self.extent
            loss = loss + alpha * geo
            geometry = geo.item()
        if self.step == 0:
            self.initial_loss = mse  # the ablation's "loss at step 0" (photometric MSE), with or without init
        self.optimizer.zero_grad(set_to_none=True)  # the kernel's gradient becomes .grad, no copy
        loss.backward()
        f, r = self.field, self.field.resolution
        sparse = (f.index, f.vertices) if f.sparse else (None, None)
        tv = add_tv_grad(f.density, r, cfg.tv_voxels, gamma * cfg.tv_density, self.generator, *sparse)
        tv += add_tv_grad(f.colour, r, cfg.tv_voxels, gamma * self.tv_colour, self.generator, *sparse)
        self.optimizer.step()
        self.step += 1
        if self.step >= cfg.occupancy_warmup and self.step % cfg.occupancy_every == 0:
            self.update_occupancy()
        return {"loss": loss.item() + tv, "appearance": appearance.item(), "geometry": geometry, "tv": tv,
                "psnr": -10 * math.log10(max(mse, 1e-10)), "resolution": r,
                "samples_per_ray": out["samples_per_ray"], "occupied": self.occupancy.fraction, "lr": lr,
                "allocated": (len(f.density) - 1) / r ** 3 if f.sparse else 1.0}

    def _set_learning_rate(self, lr: float) -> None:
        """``lr`` on the environment map, scaled per param group (density: ``density_lr``, colour: ``colour_lr``)."""
        for group in self.optimizer.param_groups:
            group["lr"] = lr * group["lr_scale"]

    def _opacity_entropy(self, opacity: torch.Tensor) -> torch.Tensor | float:
        """``opacity_entropy`` x the mean binary entropy of the rays' ``opacity (N,)`` (0 when off)."""
        if self.opacity_entropy <= 0:
            return 0.0
        o = opacity.clamp(1e-5, 1 - 1e-5)
        return self.opacity_entropy * -(o * o.log() + (1 - o) * (1 - o).log()).mean()

    def state_dict(self) -> dict:
        """Everything but the field itself that a resumed run needs."""
        return {"step": self.step, "elapsed": self.elapsed, "stage": self.stage, "tail_end": self.tail_end,
                "optimizer": self.optimizer.state_dict(), "generator": self.generator.get_state(),
                "envmap": None if self.envmap is None else self.envmap.state_dict()}

    def load_state(self, field: GridField, occupancy: OccupancyGrid | None, state: dict) -> None:
        self.field = field
        if occupancy is not None:
            self.occupancy = occupancy
        if self.envmap is not None and state.get("envmap") is not None:
            self.envmap.load_state_dict(state["envmap"])
        self.optimizer = self._make_optimizer()
        if len(state["optimizer"]["param_groups"]) != len(self.optimizer.param_groups):
            raise VitrinaError("this checkpoint's optimiser state is from an older vitrina (its parameter groups "
                               "differ): resume it with the version that wrote it, or train afresh")
        self.optimizer.load_state_dict(state["optimizer"])
        self.step, self.elapsed, self.stage = state["step"], state["elapsed"], state["stage"]
        self.tail_end = state.get("tail_end")
        self.generator.set_state(state["generator"])

    def render_frame(self, i: int) -> np.ndarray:
        """Frame i of the scene rendered at its resolution, ``(H, W, 3)`` float32."""
        return render_image(self.field, self.scene.cameras, i, self.sample_step, self.occupancy,
                            self.envmap if self.envmap is not None else self.background,
                            self.config.early_stop)["rgb"]


def train(scene: Scene, config: TrainConfig, train_frames=None, log=print) -> Trainer:
    trainer = Trainer(scene, config, train_frames, log)
    trainer.fit()
    return trainer
