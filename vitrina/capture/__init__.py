"""Capture: photos or a video of a product -> a posed, normalised ``scene/`` (DESIGN.md, Formats).

    from vitrina.capture import CaptureConfig, process
    report = process("photos/", "scene/", CaptureConfig(max_size=800), log=print)

Modules: :mod:`~vitrina.capture.intake` (photo/video reading, blur/exposure/size checks),
:mod:`~vitrina.capture.sfm` (pycolmap SfM, undistortion, :func:`triangulate_known_poses` for posed
datasets), :mod:`~vitrina.capture.normalize` (origin, scale, up), :mod:`~vitrina.capture.depth`
(sparse depth maps), :mod:`~vitrina.capture.metrics` (pose error after a similarity alignment).
"""
from vitrina.capture.depth import sparse_depth
from vitrina.capture.intake import CaptureError
from vitrina.capture.metrics import PoseErrors, pose_errors
from vitrina.capture.normalize import Normalization, compute_normalization
from vitrina.capture.pipeline import REPORT_NAME, CaptureConfig, process
from vitrina.capture.sfm import SparseModel, triangulate_known_poses

__all__ = ["REPORT_NAME", "CaptureConfig", "CaptureError", "Normalization", "PoseErrors", "SparseModel",
           "compute_normalization", "pose_errors", "process", "sparse_depth", "triangulate_known_poses"]
