"""Small file helpers shared by the readers: image headers, 8-bit maps, JSON fields.

Every error is a :class:`CaptureError` that names the file (and the key, for JSON).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from insitu.capture.imageio import _budget, open_header, read_text
from insitu.errors import CaptureError

MAX_JSON_BYTES = 8 << 20
"""Largest JSON metadata file parsed (a 10 000-frame transforms.json is about 5 MB; parsed,
8 MB of numbers take some 60 MB)."""

# Modes Pillow gives single-channel 16-bit PNGs ("I" in older versions).
_DEPTH_MODES = {"I;16", "I;16B", "I;16L", "I;16N", "I"}


def _header(path: Path) -> Image.Image:
    return open_header(path)  # lazy: reads the header only (and checks the pixel limit)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image as stored, from its header."""
    with _header(path) as img:
        return int(img.width), int(img.height)


def aspect_matches(a: tuple[int, int], b: tuple[int, int]) -> bool:
    """True when two (w, h) sizes have the same aspect ratio within 1% (K scales between them)."""
    return abs(a[0] * b[1] - a[1] * b[0]) <= 0.01 * a[0] * b[1]


def check_depth_header(path: Path) -> None:
    """Fail early (at open time) when a depth image is not single-channel 16-bit."""
    with _header(path) as img:
        if img.mode not in _DEPTH_MODES:
            raise CaptureError(
                f"{path}: depth must be a single-channel 16-bit image, got mode {img.mode} "
                "(an 8-bit or colour rendering of depth has lost its units)"
            )


def read_u8_map(path: Path, *, max_value: int | None = None) -> np.ndarray:
    """(h, w) uint8 single-channel image, e.g. a confidence map, optionally range-checked."""
    with _header(path) as img:
        try:
            budget = _budget.get()
            if budget is not None:
                budget.admit(img, path)
            img.load()
        except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
            raise CaptureError(f"{path}: unreadable image ({exc})") from None
        arr = np.asarray(img)
    if arr.ndim != 2 or arr.dtype != np.uint8:
        raise CaptureError(
            f"{path}: expected a single-channel 8-bit image, got shape {arr.shape} {arr.dtype}"
        )
    if max_value is not None and arr.size and int(arr.max()) > max_value:
        raise CaptureError(f"{path}: values up to {int(arr.max())}, expected 0..{max_value}")
    return arr


def load_json(path: Path) -> dict:
    """A JSON object from a file."""
    try:
        data = json.loads(read_text(path, max_bytes=MAX_JSON_BYTES))
    except (json.JSONDecodeError, RecursionError) as exc:
        raise CaptureError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise CaptureError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def json_numbers(obj: dict, key: str, n: int, where: str) -> np.ndarray:
    """``obj[key]`` as ``n`` float64 numbers (nested lists are flattened; inf/NaN kept).

    Numbers written as strings ("inf", "-inf", "nan") are accepted, since JSON has no
    spelling for them and some writers quote them.
    """
    if key not in obj:
        raise CaptureError(f"{where}: key {key!r} is missing")
    try:
        values = np.array(obj[key], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise CaptureError(f"{where}: key {key!r} is not a list of numbers") from None
    if values.size != n:
        raise CaptureError(f"{where}: key {key!r} has {values.size} numbers, expected {n}")
    return values


def json_number(obj: dict, key: str, where: str, *, default: float | None = None) -> float:
    """``obj[key]`` as a finite float (``default`` when absent, if given)."""
    if key not in obj:
        if default is None:
            raise CaptureError(f"{where}: key {key!r} is missing")
        return default
    value = obj[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise CaptureError(f"{where}: key {key!r} must be a finite number, got {value!r}")
    return float(value)
