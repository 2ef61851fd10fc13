"""Geometry: cameras, projections, Sim(3) alignment, focal recovery. Conventions in camera.py."""

from .camera import depth_to_points_normalized, intrinsics_from_focal_center, normalized_view_plane_uv
from .focal import recover_focal_shift
from .pointmaps import depth_to_points, pairs_from_ground_truth, pixel_grid, project_points, transform_points
from .sim3 import Sim3, umeyama

__all__ = [
    "depth_to_points_normalized",
    "intrinsics_from_focal_center",
    "normalized_view_plane_uv",
    "recover_focal_shift",
    "depth_to_points",
    "pairs_from_ground_truth",
    "pixel_grid",
    "project_points",
    "transform_points",
    "Sim3",
    "umeyama",
]
