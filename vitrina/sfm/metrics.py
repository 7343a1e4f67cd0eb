"""Pose accuracy of a reconstruction against reference cameras, up to a similarity transform."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vitrina.interrupts import import_pycolmap

pycolmap = import_pycolmap()  # keeps SIGTERM vitrina's (see vitrina.interrupts)


@dataclass
class PoseErrors:
    """Per-camera errors after aligning the estimate to the reference.

    ``rotation_deg (N,)`` geodesic angle between aligned and reference camera orientations;
    ``center (N,)`` camera-centre distance in reference units; ``spread`` the largest distance between
    two reference centres, so ``center / spread`` is a unit-free relative error; ``sim3 (4, 4)`` maps
    estimated world points to the reference world (scale included).
    """

    rotation_deg: np.ndarray
    center: np.ndarray
    spread: float
    sim3: np.ndarray

    def summary(self) -> dict:
        return {"rotation_median_deg": float(np.median(self.rotation_deg)),
                "rotation_max_deg": float(np.max(self.rotation_deg)),
                "center_median_rel": float(np.median(self.center) / self.spread),
                "center_max_rel": float(np.max(self.center) / self.spread)}


def pose_errors(c2w_est: np.ndarray, c2w_ref: np.ndarray) -> PoseErrors:
    """Compare ``(N, 4, 4)`` camera-to-world poses (same convention, same frame order).

    The similarity is fitted on camera centres (pycolmap's Umeyama ``estimate_sim3d``); at least
    three centres that are not collinear are needed.
    """
    est, ref = np.asarray(c2w_est, dtype=np.float64), np.asarray(c2w_ref, dtype=np.float64)
    sim = pycolmap.estimate_sim3d(est[:, :3, 3], ref[:, :3, 3])
    if sim is None:
        raise ValueError("cannot align the cameras: their centres are degenerate (fewer than 3 or collinear)")
    rotation = sim.rotation.matrix()
    aligned_centres = sim.scale * est[:, :3, 3] @ rotation.T + sim.translation
    relative = np.einsum("nji,jk,nkl->nil", ref[:, :3, :3], rotation, est[:, :3, :3])  # R_ref^T R R_est
    cos = np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    diffs = ref[:, None, :3, 3] - ref[None, :, :3, 3]
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = sim.scale * rotation, sim.translation
    return PoseErrors(rotation_deg=np.degrees(np.arccos(cos)),
                      center=np.linalg.norm(aligned_centres - ref[:, :3, 3], axis=1),
                      spread=float(np.linalg.norm(diffs, axis=-1).max()), sim3=matrix)
