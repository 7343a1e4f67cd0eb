"""Placing a dynamic object in a static scene: marker alignment (Umeyama inside RANSAC, re-projection
error in pixels) and the composition folder that renders both runs jointly.

    from vitrina.compose import compose_runs, composition_renderer
    report = compose_runs("room_run/", "watch_run/", "markers.json", "composition/")
"""
from vitrina.compose.align import Similarity, fit_similarity, reprojection_error, triangulate
from vitrina.compose.composition import (compose_runs, composition_renderer, eval_composition, is_composition,
                                         load_composition)

__all__ = ["Similarity", "compose_runs", "composition_renderer", "eval_composition", "fit_similarity",
           "is_composition", "load_composition", "reprojection_error", "triangulate"]
