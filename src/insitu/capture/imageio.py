"""The one image reader of every capture format: colour, 16-bit depth and 8-bit maps (and
the small text files beside them), with errors that name the file, under pixel limits checked
from the header before anything is decoded. The rules for what a depth image may be live
here only (:data:`DEPTH_MODES`).

:func:`image_limits` sets, for the reads of the current thread (or task) inside it, the most
pixels one image and all images together may have; the server wraps every upload's check in
it, so a 99 KB PNG claiming 12000 x 12000 pixels costs a header read, not gigabytes.
Images received as bytes (live frames) are read by the same functions, as :class:`ImageBytes`.
"""

from __future__ import annotations

import contextlib
import contextvars
import io
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from insitu.errors import CaptureError

# Pillow's own bomb check raises DecompressionBombError (not an OSError) past twice its limit.
_UNREADABLE = (
    UnidentifiedImageError,
    OSError,
    SyntaxError,
    ValueError,
    Image.DecompressionBombError,
)


@dataclass
class ImageBudget:
    """Pixel limits of a set of image reads (one upload's check)."""

    max_image_pixels: int | None = None
    """Most pixels of one image (width x height)."""
    max_total_pixels: int | None = None
    """Most pixels of all images read together."""
    used: int = 0
    """Pixels of the images read so far."""

    def admit(self, img: Image.Image, path: Path | ImageBytes) -> None:
        """Count an opened (not yet decoded) image; raise CaptureError over a limit."""
        pixels = int(img.width) * int(img.height)
        if self.max_image_pixels is not None and pixels > self.max_image_pixels:
            raise CaptureError(
                f"{path}: the image is {img.width} x {img.height} pixels, over the limit of "
                f"{self.max_image_pixels:,} pixels per image"
            )
        self.used += pixels
        if self.max_total_pixels is not None and self.used > self.max_total_pixels:
            raise CaptureError(
                f"{path}: the capture's images have more than {self.max_total_pixels:,} pixels "
                "in all (the limit per capture)"
            )


@dataclass(frozen=True)
class ImageBytes:
    """An image file's bytes received rather than read from disk (a live frame's colour or
    depth), read by the functions of this module like a file; ``name`` is how messages
    call it (e.g. ``frame 12: color``)."""

    data: bytes
    name: str

    def __str__(self) -> str:
        return self.name


_budget: contextvars.ContextVar[ImageBudget | None] = contextvars.ContextVar(
    "insitu_image_budget", default=None
)


@contextlib.contextmanager
def image_limits(
    max_image_pixels: int | None = None, max_total_pixels: int | None = None
) -> Iterator[ImageBudget]:
    """Limit the images decoded inside the block (this thread or task only)."""
    budget = ImageBudget(max_image_pixels, max_total_pixels)
    token = _budget.set(budget)
    try:
        yield budget
    finally:
        _budget.reset(token)


def open_header(path: Path | ImageBytes) -> Image.Image:
    """The image opened lazily (its header read, nothing decoded), within the pixel limit
    of one image (the running total is counted by full reads only)."""
    if isinstance(path, ImageBytes):
        source: object = io.BytesIO(path.data)
    elif not path.is_file():
        raise CaptureError(f"{path}: file is missing")
    else:
        source = path
    try:
        img = Image.open(source)
    except Image.DecompressionBombError as exc:  # its header claims a huge size
        raise CaptureError(f"{path}: refused before decoding: {exc}") from None
    except UnidentifiedImageError as exc:
        reason = "not a PNG, JPEG or other known image format" if source is not path else exc
        raise CaptureError(f"{path}: unreadable image ({reason})") from None
    except _UNREADABLE as exc:
        raise CaptureError(f"{path}: unreadable image ({exc})") from None
    budget = _budget.get()
    if budget is not None and budget.max_image_pixels is not None:
        if img.width * img.height > budget.max_image_pixels:
            img.close()
            ImageBudget(budget.max_image_pixels).admit(img, path)  # raises with the message
    return img


def _open(path: Path | ImageBytes) -> Image.Image:
    img = open_header(path)
    budget = _budget.get()
    try:
        if budget is not None:
            budget.admit(img, path)
        img.load()
    except CaptureError:
        img.close()
        raise
    except _UNREADABLE as exc:
        img.close()
        raise CaptureError(f"{path}: unreadable image ({exc})") from None
    return img


DEPTH_MODES = frozenset({"I;16", "I;16B", "I;16L", "I;16N", "I"})
"""Pillow modes of a single-channel 16-bit image (older Pillow opens 16-bit PNGs as "I"):
the only depth images accepted, since an 8-bit or colour rendering of depth lost its units."""


def _depth_mode_error(path: Path | ImageBytes, img: Image.Image, shape: str = "") -> CaptureError:
    return CaptureError(
        f"{path}: depth must be a single-channel 16-bit image, got mode {img.mode}{shape} "
        "(an 8-bit or colour rendering of depth has lost its units)"
    )


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image as stored, from its header."""
    with open_header(path) as img:
        return int(img.width), int(img.height)


def aspect_matches(a: tuple[int, int], b: tuple[int, int]) -> bool:
    """True when two (w, h) sizes have the same aspect ratio within 1% (K scales between them)."""
    return abs(a[0] * b[1] - a[1] * b[0]) <= 0.01 * a[0] * b[1]


def check_depth_header(path: Path) -> None:
    """Fail early (at open time, from the header) when a depth image is not 16-bit."""
    with open_header(path) as img:
        if img.mode not in DEPTH_MODES:
            raise _depth_mode_error(path, img)


def read_color(path: Path | ImageBytes, scale: float = 1.0) -> np.ndarray:
    """(H, W, 3) uint8 RGB, optionally resized by ``scale`` (area filter when shrinking)."""
    img = _open(path)
    if img.mode != "RGB":
        if img.mode in DEPTH_MODES or img.mode == "F":
            raise CaptureError(f"{path}: expected a colour image, got a {img.mode} image")
        img = img.convert("RGB")
    if scale != 1.0:
        size = (max(1, round(img.width * scale)), max(1, round(img.height * scale)))
        img = img.resize(size, Image.Resampling.BOX if scale < 1 else Image.Resampling.BILINEAR)
    return np.asarray(img, dtype=np.uint8)


def read_depth_u16(path: Path | ImageBytes) -> np.ndarray:
    """(h, w) uint16 depth image, as stored (no unit conversion).

    Raises:
        CaptureError: missing, unreadable, or not a single-channel 16-bit image.
    """
    img = _open(path)
    arr = np.asarray(img)
    if img.mode not in DEPTH_MODES or arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32):
        raise _depth_mode_error(path, img, f" with shape {arr.shape}")
    if arr.dtype == np.int32:  # mode "I": 32-bit storage, so the 16-bit range is checked
        if arr.size and (arr.min() < 0 or arr.max() > 65535):
            raise CaptureError(f"{path}: depth values outside the 16-bit range")
        arr = arr.astype(np.uint16)
    return arr


def read_u8_map(path: Path, *, max_value: int | None = None) -> np.ndarray:
    """(h, w) uint8 single-channel image, e.g. a confidence map, optionally range-checked."""
    img = _open(path)
    arr = np.asarray(img)
    if arr.ndim != 2 or arr.dtype != np.uint8:
        raise CaptureError(
            f"{path}: expected a single-channel 8-bit image, got shape {arr.shape} {arr.dtype}"
        )
    if max_value is not None and arr.size and int(arr.max()) > max_value:
        raise CaptureError(f"{path}: values up to {int(arr.max())}, expected 0..{max_value}")
    return arr


MAX_TEXT_BYTES = 8 << 20
"""Largest text file (trajectory, frame list) a reader parses: some 100 000 lines of a TUM
file, 30 times its longest sequence, and a bound on what parsing a hostile one costs (a
line parsed is a few hundred bytes of Python objects)."""


def read_text(path: Path, *, max_bytes: int = MAX_TEXT_BYTES) -> str:
    """A text file's contents, refused over ``max_bytes`` (checked before reading)."""
    if not path.is_file():
        raise CaptureError(f"{path}: file is missing")
    size = path.stat().st_size
    if size > max_bytes:
        raise CaptureError(
            f"{path}: {size:,} bytes, over the limit of {max_bytes:,} for a text file"
        )
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise CaptureError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A whitespace-separated text matrix of the given shape."""
    text = read_text(path, max_bytes=64 * 1024)
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise CaptureError(f"{path}: not a numeric matrix") from None
    if values.size != shape[0] * shape[1]:
        raise CaptureError(
            f"{path}: expected {shape[0]}x{shape[1]} = {shape[0] * shape[1]} numbers, "
            f"found {values.size}"
        )
    return values.reshape(shape)
