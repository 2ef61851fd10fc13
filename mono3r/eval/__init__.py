"""Evaluation: the paper's metrics."""

from .metrics import pointcloud_metrics, pose_metrics, relative_pose_errors

__all__ = ["pointcloud_metrics", "pose_metrics", "relative_pose_errors"]
