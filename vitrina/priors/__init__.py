"""Priors for sparse-input training: geometry from the SfM points (:mod:`.geometry`). The semantic
masks are made by :mod:`vitrina.segment`; their weights enter the appearance loss in the trainer."""
from vitrina.priors.geometry import GeometryPrior, GeometryPriorConfig, build_geometry_prior, prior_depths

__all__ = ["GeometryPrior", "GeometryPriorConfig", "build_geometry_prior", "prior_depths"]
