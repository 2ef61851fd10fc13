"""Image loading: the one place photos become network inputs.

Reproduces DUSt3R's ``load_images`` preprocessing exactly:
- EXIF orientation is applied first, then the image becomes RGB (alpha dropped without
  compositing, grayscale replicated; 16-bit images are scaled to 8 bits first).
- ``size == 224``: the *short* side is resized to 224, then a centred 224x224 crop.
- other sizes: the *long* side is resized to ``size``, then a centred crop to multiples of
  ``patch_size``; a square result becomes 4:3 landscape unless ``square_ok``.
- LANCZOS when shrinking, BICUBIC when enlarging. Output ``img`` is ``(1, 3, H, W)`` in
  ``[-1, 1]``; ``true_shape`` is ``(1, 2)`` int32 ``[H, W]``.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import PIL.Image
import PIL.ImageOps
import torch

IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}

# Checked from the header, before any pixel is decoded.
MAX_PIXELS = 100_000_000  # 100 MP: a larger "photo" is a decompression bomb or not a photo
MAX_ASPECT = 8.0  # long side / short side: beyond it the centre crop keeps almost nothing
MIN_SIDE = 16  # pixels


class ImageLoadError(ValueError):
    pass


@dataclass
class View:
    """One preprocessed image. Also readable as a dict (``view['img']``) like upstream's views."""

    img: torch.Tensor  # (1, 3, H, W) float32 in [-1, 1]
    true_shape: torch.Tensor  # (1, 2) int32 [H, W]
    idx: int
    instance: str
    name: str  # source file name
    original_hw: tuple[int, int]  # after EXIF orientation, before resizing
    # (3, 3) float64: network pixel coordinates -> the photo's (continuous, pixel centres at
    # +0.5 in both): undoes the crop and the resize.
    photo_from_network: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __getitem__(self, key: str):
        return getattr(self, key)

    def keys(self):
        return ("img", "true_shape", "idx", "instance", "name", "original_hw", "photo_from_network")

    def cropped(self, top: int, left: int, h: int, w: int) -> View:
        """This view cut to the ``h x w`` window at ``(top, left)`` of its network image."""
        shift = np.array([[1.0, 0, left], [0, 1, top], [0, 0, 1]])
        img = self.img[..., top : top + h, left : left + w].contiguous()
        shape = torch.tensor([[h, w]], dtype=torch.int32)
        return View(img, shape, self.idx, self.instance, self.name, self.original_hw, self.photo_from_network @ shift)

    @property
    def rgb(self) -> np.ndarray:
        """``(H, W, 3)`` uint8 colours of the network input."""
        x = ((self.img[0].permute(1, 2, 0) + 1) * 127.5).round().clamp(0, 255)
        return x.to(torch.uint8).cpu().numpy()


def open_rgb(path: str | Path) -> PIL.Image.Image:
    """Open an image file as 8-bit RGB with EXIF orientation applied; clear error on failure."""
    path = Path(path)
    if not path.is_file():
        raise ImageLoadError(f"{path}: no such image file")
    if path.stat().st_size == 0:
        raise ImageLoadError(f"{path}: file is empty, expected an image")
    try:
        with warnings.catch_warnings():
            # PIL's own bomb warning: our header check below is the stricter one.
            warnings.simplefilter("ignore", PIL.Image.DecompressionBombWarning)
            with PIL.Image.open(path) as im:
                check_image_size(path, im.width, im.height)
                im.load()
                im = PIL.ImageOps.exif_transpose(im)
    except PIL.Image.DecompressionBombError as e:
        raise ImageLoadError(f"{path}: refused as a decompression bomb ({e})") from None
    except (PIL.UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        if isinstance(e, ImageLoadError):
            raise
        raise ImageLoadError(f"{path}: cannot read as an image ({str(e)[:200]})") from None
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        a = np.asarray(im, dtype=np.float64)
        im = PIL.Image.fromarray(np.clip(a / 257.0 + 0.5, 0, 255).astype(np.uint8))
    elif im.mode == "F":
        a = np.asarray(im, dtype=np.float64)
        im = PIL.Image.fromarray(np.clip(a * 255.0 + 0.5, 0, 255).astype(np.uint8))
    return im.convert("RGB")


def check_image_size(path, width: int, height: int) -> None:
    """Refuse, from the header alone, what is no photo to reconstruct: no pixels, fewer than
    :data:`MIN_SIDE` on a side, more than :data:`MAX_PIXELS`, or an aspect beyond :data:`MAX_ASPECT`."""
    if width <= 0 or height <= 0:
        raise ImageLoadError(f"{path}: image has zero size ({width}x{height})")
    if width * height > MAX_PIXELS:
        raise ImageLoadError(
            f"{path}: {width}x{height} is {width * height / 1e6:.0f} MP, more than the {MAX_PIXELS / 1e6:.0f} MP "
            "accepted (a decompression bomb, or downscale it first)"
        )
    if min(width, height) < MIN_SIDE:
        raise ImageLoadError(f"{path}: {width}x{height} is below {MIN_SIDE} px on a side, expected a photo")
    if max(width, height) > MAX_ASPECT * min(width, height):
        raise ImageLoadError(
            f"{path}: {width}x{height} has aspect {max(width, height) / min(width, height):.1f}:1, beyond the "
            f"{MAX_ASPECT:.0f}:1 accepted (crop it first)"
        )


def preprocess_geometry(w: int, h: int, size: int, square_ok: bool = False, patch_size: int = 16):
    """The resize target ``(W', H')``, filter, and integer crop box ``(l, t, r, b)`` that
    :func:`preprocess` applies to a ``w x h`` image (also used to crop ground truth alike)."""
    long_side = round(size * max(w / h, h / w)) if size == 224 else size
    current = max(w, h)
    interp = PIL.Image.LANCZOS if current > long_side else PIL.Image.BICUBIC
    nw, nh = (int(round(s * long_side / current)) for s in (w, h))
    cx, cy = nw // 2, nh // 2
    if size == 224:
        half = min(cx, cy)
        box = (cx - half, cy - half, cx + half, cy + half)
    else:
        halfw = ((2 * cx) // patch_size) * patch_size / 2
        halfh = ((2 * cy) // patch_size) * patch_size / 2
        if not square_ok and nw == nh:
            halfh = 3 * halfw / 4
        box = (cx - halfw, cy - halfh, cx + halfw, cy + halfh)
    # PIL rounds a float crop box; do the same so image and geometry agree.
    return (nw, nh), interp, tuple(int(round(b)) for b in box)


def photo_from_network(w: int, h: int, size: int, square_ok: bool = False, patch_size: int = 16) -> np.ndarray:
    """``(3, 3)``: the affine map from network pixel coordinates to the ``w x h`` photo's, for
    the resize and crop :func:`preprocess` applies (continuous coordinates, pixel centres at +0.5
    in both: a resize scales them, a crop shifts them)."""
    (nw, nh), _, (left, top, _, _) = preprocess_geometry(w, h, size, square_ok, patch_size)
    sx, sy = w / nw, h / nh
    return np.array([[sx, 0.0, sx * left], [0.0, sy, sy * top], [0.0, 0.0, 1.0]])


def preprocess(img: PIL.Image.Image, size: int, square_ok: bool = False, patch_size: int = 16) -> PIL.Image.Image:
    """Resize and centre-crop an RGB PIL image as described in the module docstring."""
    new_size, interp, box = preprocess_geometry(img.width, img.height, size, square_ok, patch_size)
    return img.resize(new_size, interp).crop(box)


def to_tensor(img: PIL.Image.Image) -> torch.Tensor:
    """RGB PIL image -> ``(1, 3, H, W)`` float32 in ``[-1, 1]``."""
    a = torch.from_numpy(np.asarray(img, dtype=np.uint8).copy()).permute(2, 0, 1).float()
    return ((a / 255.0 - 0.5) / 0.5)[None]


def list_images(inputs: str | Path | Iterable[str | Path]) -> list[Path]:
    """Expand a folder (sorted, image extensions only) or a list of files/folders."""
    items = [inputs] if isinstance(inputs, (str, Path)) else list(inputs)
    paths: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_EXTENSIONS)
            if not found:
                raise ImageLoadError(f"{p}: folder contains no images ({', '.join(sorted(IMAGE_EXTENSIONS))})")
            paths.extend(found)
        else:
            paths.append(p)
    return paths


def load_images(
    inputs: str | Path | Iterable[str | Path],
    size: int = 224,
    square_ok: bool = False,
    patch_size: int = 16,
) -> list[View]:
    """Load and preprocess images (a folder, or a list of files) for the pairwise network."""
    if size <= 0 or size % patch_size:
        raise ValueError(f"size={size}: expected a positive multiple of patch_size={patch_size}")
    views = []
    for idx, path in enumerate(list_images(inputs)):
        im = open_rgb(path)
        if min(im.width, im.height) < size / 2:
            warnings.warn(
                f"{path}: {im.width}x{im.height} is far below the network size {size}; it is upscaled and the "
                "result will be blurry",
                stacklevel=2,
            )
        out = preprocess(im, size, square_ok, patch_size)
        img = to_tensor(out)
        views.append(
            View(
                img=img,
                true_shape=torch.tensor([img.shape[-2:]], dtype=torch.int32),
                idx=idx,
                instance=str(idx),
                name=path.name,
                original_hw=(im.height, im.width),
                photo_from_network=photo_from_network(im.width, im.height, size, square_ok, patch_size),
            )
        )
    return views
