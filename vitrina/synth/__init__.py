"""Procedural advertising scenes rendered by vitrina itself, with exact ground truth.

A product ("watch", "bottle" or "box", with fine procedural texture and a specular highlight) on a
stand in a textured room or a plain studio (``SynthConfig.set``), ray traced analytically in NumPy
(float64 geometry): exact cameras, z-depth and 3-class label maps (0 background, 1 stand, 2 product).
Static captures are a ring or hemisphere of handheld phone photos; dynamic clips turn the product
about its vertical axis and pulse the light, one camera per frame (D-NeRF style), optionally without
the product for composition.

    from vitrina.synth import SynthConfig, render_static, render_dynamic
    scene = render_static(SynthConfig(product="bottle", n_views=20))
    clip = render_dynamic(SynthConfig(product="watch", width=200, height=150), n_frames=30)

The geometry (:func:`scene_primitives`, :class:`Primitive`) is public so that tests can check
renders against the analytic surfaces.
"""
from vitrina.synth.geometry import (PRODUCTS, SETS, STAND_TOP, Primitive, intersect, product_primitives,
                                    scene_primitives, stand_markers, trace)
from vitrina.synth.render import (SCENE_BOX, Renders, SynthConfig, capture_cameras, clip_cameras,
                                  light_intensity, product_yaw, render_dynamic, render_static,
                                  render_views)

__all__ = ["PRODUCTS", "SCENE_BOX", "SETS", "STAND_TOP", "Primitive", "Renders", "SynthConfig", "capture_cameras",
           "clip_cameras", "intersect", "light_intensity", "product_primitives", "product_yaw",
           "render_dynamic", "render_static", "render_views", "scene_primitives", "stand_markers", "trace"]
