"""Semantic masks of a capture: 0 background, 1 stand, 2 product, one label map per image.

No learned weights: the masks come from the capture itself. Sparse SfM points give the support plane,
the product's points and box and whether the support is a stand (:mod:`~vitrina.segment.geometry`);
GrabCut cuts each image by color inside the box's projection, and a voxel volume that keeps what
most views call product makes the views agree (:mod:`~vitrina.segment.refine`). A user's masks
always win, and a dataset's own masks are read as they are (:mod:`~vitrina.segment.masks`).

    from vitrina.segment import SegmentConfig, segment, save
    seg = segment(scene, SegmentConfig(product_box=(-0.5, -0.5, -0.4, 0.5, 0.5, 0.6)), log=print)
    save(scene, seg)                      # into the scene: masks/<stem>.png + semantic_path
    save(scene, seg, Path("out/scene"))   # or as a new scene/ with the segmented views

``vitrina segment`` and ``vitrina process`` (unless ``--no-segment``) run it.
"""
from vitrina.segment.geometry import Box, Geometry, GeometryConfig, analyse
from vitrina.segment.masks import SegmentError, class_ious, dataset_labels, iou, read_user_masks
from vitrina.segment.output import save
from vitrina.segment.pipeline import SegmentConfig, Segmentation, segment

__all__ = ["Box", "Geometry", "GeometryConfig", "SegmentConfig", "SegmentError", "Segmentation", "analyse",
           "class_ious", "dataset_labels", "iou", "read_user_masks", "save", "segment"]
