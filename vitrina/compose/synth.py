"""A composition with exact ground truth from :mod:`vitrina.synth`: the room captured without the
product, the turning product captured separately in a frame of its own (a known similarity away),
the stand's four corners as markers, and the clip with both as the ground-truth composite."""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vitrina.cameras import Cameras
from vitrina.compose.align import Similarity
from vitrina.datasets import Scene, write_scene
from vitrina.synth import SynthConfig, render_dynamic, render_static, stand_markers


@dataclass
class SynthComposition:
    static: Path  # scene/ of the room without the product (static photos)
    dynamic: Path  # scene/ of the clip, in the product capture's own frame
    truth: Path  # scene/ of the same clip with room and product, in the room's frame (the composite)
    markers: Path  # markers.json: the stand's corners in both frames (and the outliers)
    similarity: Similarity  # room frame -> product capture frame (compose recovers its inverse)


def move_scene(scene: Scene, sim: Similarity) -> Scene:
    """The same capture in a frame ``sim`` away: cameras, points and box mapped, images unchanged."""
    c2w = scene.cameras.c2w.copy()
    c2w[:, :3, :3] = sim.rotation @ c2w[:, :3, :3]
    c2w[:, :3, 3] = sim.apply(c2w[:, :3, 3])
    cams = scene.cameras
    moved = Cameras(c2w, cams.fx, cams.fy, cams.cx, cams.cy, cams.width, cams.height, cams.distortion)
    corners = np.stack(np.meshgrid(*scene.scene_box.T, indexing="ij"), -1).reshape(-1, 3)
    box = sim.apply(corners)
    out = replace(scene, cameras=moved, points=None if scene.points is None else sim.apply(scene.points),
                  scene_box=np.stack([box.min(0), box.max(0)]))
    out.depths = None if scene.depths is None else scene.depths * sim.scale
    return out


def make_synth_composition(out: Path, config: SynthConfig, n_frames: int = 24, outliers: int = 2,
                           seed: int = 0) -> SynthComposition:
    """Write the three scenes and the markers under ``out``. Shadows and the light pulse are off in
    ``config``'s copy: the room photographed alone cannot show the product's shadow, so only then is
    the clip an exact composite of the two captures."""
    out = Path(out)
    config = replace(config, shadows=False, pulse_amount=0.0)
    rng = np.random.default_rng(seed)
    sim = Similarity(1.3, Rotation.from_euler("zyx", [35, 10, -5], degrees=True).as_matrix(), np.array([0.4, -0.2, 0.3]))
    clip = render_dynamic(config, n_frames, with_product=True)
    static = render_static(config, with_product=False)
    paths = SynthComposition(write_scene(static, out / "room", overwrite=True),
                             write_scene(move_scene(clip, sim), out / "product", overwrite=True),
                             write_scene(clip, out / "truth", overwrite=True), out / "markers.json", sim)
    room_markers = stand_markers()
    product_markers = sim.apply(room_markers)
    if outliers:  # mis-clicked markers: RANSAC must leave them out
        room_markers = np.concatenate([room_markers, rng.uniform(-0.5, 0.5, (outliers, 3))])
        product_markers = np.concatenate([product_markers, rng.uniform(-0.5, 0.5, (outliers, 3))])
    import json

    paths.markers.write_text(json.dumps({"static": room_markers.tolist(), "dynamic": product_markers.tolist()}))
    return paths
