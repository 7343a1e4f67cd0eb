"""Training settings: :class:`TrainConfig` (a static scene) and :class:`DynamicTrainConfig` (a clip).

Each field says what it does and its unit; why a default is what it is, with the measurement, is in
``docs/benchmarks.md`` ("Training design"). ``None`` means "chosen per scene at start": the trainer
resolves it once, logs why and writes the value to the run's ``config.json`` (``resolved``).
"""
from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as dataclass_field  # (a config field is called "field")
from typing import Literal

from vitrina.configs import check
from vitrina.fields.deformation import DeformationFieldConfig
from vitrina.fields.grid import GridFieldConfig
from vitrina.priors import GeometryPriorConfig

SEMANTIC_WEIGHTS = (0.1, 0.2, 0.7)  # the paper's L_app weights: background, stand, product
# a capture whose viewing axes all lie within this angle of their mean is forward-facing (fern: 10
# degrees; lego-20: 92, DTU-20: 60, the synth composition's room: 75)
FORWARD_FACING_DEGREES = 30.0


@dataclass
class TrainConfig:
    # budgets: schedules run on whichever is used up first
    budget_minutes: float = 10.0  # wall-clock training time (loading, logging and checkpoints not counted)
    max_steps: int = 100_000
    rays_per_step: int = 4096
    seed: int = 0
    # the field
    field: GridFieldConfig = dataclass_field(default_factory=GridFieldConfig)
    resolution_schedule: tuple = ((0.0, 64), (0.15, 96), (0.35, 144), (0.55, 192))  # (fraction of budget, R)
    step_ratio: float = 0.6  # ray-marching step, in voxels of the current grid
    box: Literal["scene", "points"] = "scene"  # the scene box, or around the sparse points (a room)
    box_scale: float | None = None  # scene box scaled about its centre; None: 1.5 before an envmap, else 1
    box_margin: float = 0.02  # box="points": margin, a fraction of the points' extent each side
    shrink_box: bool = True  # at each growth stage, fit the box to the occupied cells ...
    shrink_margin: int = 2  # ... plus this many cells
    sparse: bool = True  # allocate only vertices near occupied cells once occupancy is known
    sparse_margin: int = 1  # occupancy cells around an occupied one whose vertices are allocated
    sparse_max_fraction: float = 0.7  # above this share allocated the grid stays dense
    ndc: bool = True  # a forward-facing capture's field in normalised device coordinates
    ndc_resolution_schedule: tuple = ((0.0, 64), (0.15, 128), (0.35, 192), (0.55, 256))
    ndc_step_ratio: float = 1.0
    background: Literal["auto", "constant", "envmap"] = "auto"  # auto: constant for Blender-style data
    envmap_height: int = 64  # environment map texels from pole to pole
    # optimisation (Adam): rates drop x lr_decay at lr_decays even points of the budget and, over the
    # last `anneal` of it, fall smoothly to anneal_to x themselves
    lr: float = 0.1  # color logits (RGB) and the environment map
    density_lr: float | None = 1.5  # raw density; None: lr
    color_lr: float | None = None  # the color grid; None: lr for RGB, lr / 4 view-dependent
    lr_decay: float = 0.9
    lr_decays: int = 3
    anneal: float = 0.2
    anneal_to: float = 0.1
    # the loss L = alpha L_geo + beta L_app + gamma L_reg: (start as a fraction of the budget, alpha, beta, gamma)
    phases: tuple = ((0.0, 0.5, 0.4, 0.1), (0.4, 0.3, 0.6, 0.1))
    appearance_loss: Literal["mse", "l1"] = "mse"
    semantic_weights: tuple | None = None  # L_app weight per class (background, stand, product); None: uniform
    alpha_weight: float = 1.0  # RGBA data: + this x the error of each ray's opacity against its alpha
    tv_density: float = 6e-5  # L_reg: total variation of raw density ...
    tv_color: float | None = None  # ... and of color; None: 6e-4 for RGB, 6e-3 view-dependent
    tv_voxels: int = 20_000  # random voxels (in blocks along z) the TV is taken on per step
    opacity_entropy: float | None = None  # binary entropy of ray opacity; None: 0.05 for an object, else 0
    distortion: float | None = None  # Mip-NeRF 360 distortion; None: 0.1 before an envmap, else 0
    # occupancy (empty-space skipping)
    occupancy_resolution: int = 64
    occupancy_every: int = 100  # steps between updates
    occupancy_warmup: int = 300  # steps before the first
    occupancy_alpha: float = 1e-3  # a cell whose largest per-step alpha is below this is empty
    early_stop: float = 1e-3  # transmittance below which a ray stops
    # priors
    init_from_points: bool = True  # start density and color near the sparse points
    points: Literal["auto", "scene", "triangulate"] = "auto"  # the scene's own, or triangulated (poses fixed)
    geometry_prior: bool = True  # densify the points by Poisson first
    prior: GeometryPriorConfig = dataclass_field(default_factory=GeometryPriorConfig)
    init_radius: int = 2  # occupancy cells around a point that start occupied
    init_density: float = 6.0  # raw density added there (softplus(6 - 4) ~ 2.1 per unit)
    depth_prior: bool = False  # L_geo: rendered distance against the points' (needs geometry_prior)
    surface_confidence: float = 0.0  # L_geo weight of the Poisson surface's depth (the points': 1)
    depth_rays_per_step: int = 512  # rays with a depth target rendered per step besides the batch
    # convergence: stop when the mean loss of the last window changed by < tol (relative), after the
    # last growth stage, then train `converge_tail` steps at a tenth of the rate
    converge_window: int = 500
    converge_tol: float = 1e-5
    converge_tail: int = 200
    log_every: int = 100

    def __post_init__(self):
        check(self)


@dataclass
class DynamicTrainConfig(TrainConfig):
    """A clip: the static grid as canonical space, Δ(x, t) in the dynamic region, L_time. Defaults the
    dynamic measurements were made with where they differ from the static ones (docs/benchmarks.md)."""

    rays_per_step: int = 2048
    lr: float = 0.2
    lr_decays: int = 22
    density_lr: float | None = 1.0
    anneal: float = 0.0
    tv_density: float = 6e-4
    tv_color: float | None = 6e-3
    opacity_entropy: float | None = 0.0
    distortion: float | None = 0.0  # the deformed kernel does not compute it
    ndc: bool = False  # the deformed kernel marches world space
    sparse: bool = False  # it reads dense canonical grids
    resolution_schedule: tuple = ((0.0, 48), (0.2, 72), (0.45, 104))  # 104^3: the object stays under 5 M parameters
    occupancy_warmup: int = 150
    occupancy_every: int = 50
    # the static priors do not hold for a moving product: its label maps are object ids and the SfM
    # points see only what stands still
    semantic_weights: tuple | None = None
    points: Literal["auto", "scene", "triangulate"] = "scene"
    depth_prior: bool = False
    deformation: DeformationFieldConfig = dataclass_field(default_factory=DeformationFieldConfig)
    deformation_lr: float = 2e-3  # Adam on Δ; decays with the grid's rate
    # free: Δ alone; turntable: one rigid turn about an axis, estimated from the label maps, the product
    # trained still in its own frame by the static trainer (vitrina/train/turntable.py; the product alone)
    motion: Literal["free", "turntable"] = "free"
    time_weight: float = 0.05  # L_time; 0: the ablation without it
    time_points: int = 2048  # points of the region L_time is evaluated on per step
    # where Δ acts: from the label maps when there are some (auto), the label maps, region_box, or the
    # whole box (the ablation "deformation everywhere")
    region: Literal["auto", "masks", "box", "scene"] = "auto"
    region_box: tuple | None = None  # ((x0, y0, z0), (x1, y1, z1)), world units
    region_resolution: int = 32
    occupancy_times: int = 6  # times at which the deformed density is probed for occupancy
    dynamic_labels: tuple | None = None  # label values that move (None: "product" if named, else all but 0)
    image_scale: float = 1.0  # resize images and intrinsics on load, e.g. 0.5 for D-NeRF's 800 px
    matte: bool = False  # the product alone: pixels outside its labels become one constant color
    matte_color: tuple | None = None  # None: chosen far from the product's colors
    matte_alpha: float = 0.5  # with the matte: + this x the error of opacity against the product's mask
