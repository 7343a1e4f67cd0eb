"""Capture: photos or a video of a product -> a posed, normalised ``scene/`` (docs/architecture.md, "Run folders and files").

    from vitrina.capture import CaptureConfig, process
    report = process("photos/", "scene/", CaptureConfig(max_size=800), log=print)

Modules: :mod:`~vitrina.capture.intake` (photo/video reading, blur/exposure/size checks),
:mod:`~vitrina.sfm.reconstruct` (pycolmap SfM, undistortion, :func:`triangulate_known_poses` for posed
datasets), :mod:`~vitrina.capture.normalize` (origin, scale, up), :mod:`~vitrina.sfm.depth`
(sparse depth maps), :mod:`~vitrina.sfm.metrics` (pose error after a similarity alignment).
"""
from vitrina.capture.normalize import Normalization, compute_normalization
from vitrina.capture.pipeline import REPORT_NAME, CaptureConfig, process
from vitrina.errors import CaptureError

__all__ = ["REPORT_NAME", "CaptureConfig", "CaptureError", "Normalization", "compute_normalization", "process"]
