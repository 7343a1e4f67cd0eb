"""Differentiable volume rendering: ray-box clipping, occupancy-skipped sampling, packed compositing."""
from vitrina.render.composite import composite, composite_reference
from vitrina.render.sampling import OccupancyGrid, RaySamples, ray_box, sample_rays
from vitrina.render.volume import render_rays

__all__ = ["OccupancyGrid", "RaySamples", "composite", "composite_reference", "ray_box", "render_rays", "sample_rays"]
