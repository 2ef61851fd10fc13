"""Geometry: cameras, projections, Sim(3) alignment, focal recovery. Conventions in camera.py."""

from .camera import depth_to_points_normalized, intrinsics_from_focal_center, normalized_view_plane_uv
from .correspondences import patch_correspondences
from .focal import recover_focal_shift
from .pointmaps import depth_to_points, pairs_from_ground_truth, pixel_grid, project_points, transform_points
from .sim3 import Moments, Sim3, sim3_from_moments, umeyama, weighted_moments

__all__ = [
    "depth_to_points_normalized",
    "intrinsics_from_focal_center",
    "normalized_view_plane_uv",
    "recover_focal_shift",
    "patch_correspondences",
    "depth_to_points",
    "pairs_from_ground_truth",
    "pixel_grid",
    "project_points",
    "transform_points",
    "Moments",
    "Sim3",
    "sim3_from_moments",
    "umeyama",
    "weighted_moments",
]
