"""Synthetic scenes, training datasets and loaders."""

from .dataset import PairDataset, ViewPairDataset, dust3r_dataset, write_dataset
from .synthetic import SURFACE_CLASSES, Difficulty, SyntheticView, render_scene

__all__ = [
    "SURFACE_CLASSES",
    "Difficulty",
    "PairDataset",
    "ViewPairDataset",
    "dust3r_dataset",
    "SyntheticView",
    "render_scene",
    "write_dataset",
]
