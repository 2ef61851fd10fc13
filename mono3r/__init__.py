"""mono3r: Mono3R (monocular cues for geometric 3D reconstruction) in PyTorch."""

__version__ = "0.1.0"
