"""Image loading and every export."""

from .images import ImageLoadError, View, list_images, load_images, open_rgb

__all__ = ["ImageLoadError", "View", "list_images", "load_images", "open_rgb"]
