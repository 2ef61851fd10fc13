"""Every checkpoint format mono3r reads. Nothing else in the package reads weights."""

from .dust3r import load_pairwise, save_pairwise
from .errors import CheckpointError
from .inspect import CheckpointInfo, inspect_checkpoint
from .model_string import ModelStringError, parse_model_string
from .moge import load_monocular, save_monocular

__all__ = [
    "CheckpointError",
    "CheckpointInfo",
    "ModelStringError",
    "inspect_checkpoint",
    "load_monocular",
    "load_pairwise",
    "parse_model_string",
    "save_monocular",
    "save_pairwise",
]
