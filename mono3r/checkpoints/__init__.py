"""Every checkpoint format mono3r reads. Nothing else in the package reads weights."""

from .dust3r import load_pairwise, save_pairwise
from .errors import CheckpointError
from .inspect import CheckpointInfo, inspect_checkpoint
from .model_string import ModelStringError, parse_model_string

__all__ = [
    "CheckpointError",
    "CheckpointInfo",
    "inspect_checkpoint",
    "ModelStringError",
    "load_pairwise",
    "parse_model_string",
    "save_pairwise",
]
