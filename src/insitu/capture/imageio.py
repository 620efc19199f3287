"""Image file reading with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from insitu.errors import CaptureError


def _open(path: Path) -> Image.Image:
    if not path.is_file():
        raise CaptureError(f"{path}: file is missing")
    try:
        img = Image.open(path)
        img.load()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise CaptureError(f"{path}: unreadable image ({exc})") from None
    return img


def read_color(path: Path, scale: float = 1.0) -> np.ndarray:
    """(H, W, 3) uint8 RGB, optionally resized by ``scale`` (area filter when shrinking)."""
    img = _open(path)
    if img.mode != "RGB":
        if img.mode in ("I;16", "I;16B", "I", "F"):
            raise CaptureError(f"{path}: expected a colour image, got a {img.mode} image")
        img = img.convert("RGB")
    if scale != 1.0:
        size = (max(1, round(img.width * scale)), max(1, round(img.height * scale)))
        img = img.resize(size, Image.Resampling.BOX if scale < 1 else Image.Resampling.BILINEAR)
    return np.asarray(img, dtype=np.uint8)


def read_depth_u16(path: Path) -> np.ndarray:
    """(h, w) uint16 depth image, as stored (no unit conversion).

    Raises:
        CaptureError: missing, unreadable, or not a single-channel 16-bit image.
    """
    img = _open(path)
    arr = np.asarray(img)
    if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32):
        raise CaptureError(
            f"{path}: depth must be a single-channel 16-bit image, got mode {img.mode} "
            f"with shape {arr.shape}"
        )
    if arr.dtype == np.int32:  # PIL opens some 16-bit PNGs as mode "I"
        if arr.min() < 0 or arr.max() > 65535:
            raise CaptureError(f"{path}: depth values outside the 16-bit range")
        arr = arr.astype(np.uint16)
    return arr


def read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A whitespace-separated text matrix of the given shape."""
    if not path.is_file():
        raise CaptureError(f"{path}: file is missing")
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise CaptureError(f"{path}: not a numeric matrix") from None
    if values.size != shape[0] * shape[1]:
        raise CaptureError(
            f"{path}: expected {shape[0]}x{shape[1]} = {shape[0] * shape[1]} numbers, "
            f"found {values.size}"
        )
    return values.reshape(shape)
