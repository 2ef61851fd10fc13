"""Synthetic scenes, training datasets and loaders."""

from .dataset import DatasetMix, PairDataset, ViewPairDataset, dust3r_dataset, write_dataset
from .synthetic import SURFACE_CLASSES, Difficulty, SyntheticView, render_scene

__all__ = [
    "DatasetMix",
    "SURFACE_CLASSES",
    "Difficulty",
    "PairDataset",
    "ViewPairDataset",
    "dust3r_dataset",
    "SyntheticView",
    "render_scene",
    "write_dataset",
]
