"""JSON metadata helpers shared by the readers (images are read by
:mod:`insitu.capture.imageio`).

Every error is a :class:`CaptureError` that names the file (and the key).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from insitu.capture.imageio import read_text
from insitu.errors import CaptureError

MAX_JSON_BYTES = 8 << 20
"""Largest JSON metadata file parsed (a 10 000-frame transforms.json is about 5 MB; parsed,
8 MB of numbers take some 60 MB)."""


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
