"""Structure from motion through pycolmap: reconstructing a capture (SIFT, matching, incremental
mapping, undistortion), triangulating points for datasets whose poses are known, and pose error after
a similarity alignment. Used by capture (``vitrina process``), segment and the training priors."""
from vitrina.sfm.depth import sparse_depth
from vitrina.sfm.metrics import PoseErrors, pose_errors
from vitrina.sfm.reconstruct import CAMERA_MODELS, MATCHERS, SparseModel, scene_points, triangulate_known_poses

__all__ = ["CAMERA_MODELS", "MATCHERS", "PoseErrors", "SparseModel", "pose_errors", "scene_points",
           "sparse_depth", "triangulate_known_poses"]
