"""Durable file writes: fsync of files and folders, JSON written to disk, quiet removal."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

from insitu.errors import ConfigError

_WINDOWS = os.name == "nt"


def _jsonable(value: Any) -> Any:
    # numpy arrays and scalars, torch tensors: anything with .tolist()
    tolist = getattr(value, "tolist", None)
    if callable(tolist):
        return tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def dumps(value: Any, *, what: str, indent: int | None = None) -> str:
    """Strict JSON text of ``value``; arrays become lists; NaN/inf and unknown types raise
    :class:`ConfigError` naming ``what``."""
    try:
        return json.dumps(value, default=_jsonable, allow_nan=False, indent=indent)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{what} is not valid JSON: {exc}") from None


def finite_vector(value: Any, *, n: int) -> bool:
    return (
        isinstance(value, list)
        and len(value) == n
        and all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in value
        )
    )


def fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDWR if _WINDOWS else os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    """Make a folder's entries (creations, renames) durable; a no-op on Windows."""
    if _WINDOWS:
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> dict[str, int]:
    """fsync every file and folder under ``root``; return ``{relative posix path: bytes}``."""
    sizes: dict[str, int] = {}
    for dirpath, _dirnames, filenames in os.walk(root):
        for fname in filenames:
            path = Path(dirpath, fname)
            fsync_file(path)
            sizes[path.relative_to(root).as_posix()] = path.stat().st_size
        fsync_dir(Path(dirpath))
    return dict(sorted(sizes.items()))


def write_json(path: Path, value: Any, *, what: str) -> None:
    """Write ``value`` as indented JSON and fsync it (not the folder)."""
    text = dumps(value, what=what, indent=1)
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())


def read_json(path: Path) -> Any:
    """Parsed JSON of ``path``; ``None`` when it is missing or not valid JSON."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def remove_tree(path: Path) -> None:
    """Delete a folder (or file) if it exists, ignoring what vanishes meanwhile."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
