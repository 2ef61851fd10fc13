"""Synthetic scenes, training datasets and loaders."""

from .dataset import PairDataset, write_dataset
from .synthetic import SURFACE_CLASSES, Difficulty, SyntheticView, render_scene

__all__ = ["SURFACE_CLASSES", "Difficulty", "PairDataset", "SyntheticView", "render_scene", "write_dataset"]
