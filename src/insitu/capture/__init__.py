"""Capture readers: one small class per RGB-D format, auto-detected by :func:`open_capture`."""

from __future__ import annotations

from pathlib import Path

from insitu.capture.base import CaptureOptions, CaptureReader, SkipLog
from insitu.capture.frame import Frame
from insitu.capture.nerfstudio import NerfstudioReader
from insitu.capture.scanner3d import Scanner3DReader
from insitu.capture.scannet import ScanNetReader
from insitu.capture.sevenscenes import SevenScenesReader
from insitu.capture.tum import TumReader
from insitu.errors import CaptureError

READERS: dict[str, type[CaptureReader]] = {
    r.format_name: r
    for r in (SevenScenesReader, TumReader, Scanner3DReader, ScanNetReader, NerfstudioReader)
}
"""Built-in readers by format name."""


def detect_format(path: str | Path) -> str:
    """Name of the one format whose reader claims ``path``.

    Raises:
        CaptureError: the path is not a folder, or no reader / several readers claim it.
    """
    path = Path(path)
    if not path.is_dir():
        raise CaptureError(f"{path}: not a folder (a capture is a folder of frames)")
    matches = [name for name, reader in READERS.items() if reader.probe(path)]
    if not matches:
        layouts = "; ".join(f"{name}: {r.description}" for name, r in READERS.items())
        if not any(path.iterdir()):
            raise CaptureError(
                f"{path}: the folder is empty; a capture is a folder of colour and depth images "
                f"with camera poses and intrinsics, in one of these layouts: {layouts}"
            )
        raise CaptureError(
            f"{path}: not a known capture format (none of its files match a layout); "
            f"supported: {layouts}"
        )
    if len(matches) > 1:
        raise CaptureError(
            f"{path}: ambiguous capture format, matches {', '.join(matches)}; pass the format"
        )
    return matches[0]


def open_capture(
    path: str | Path, options: CaptureOptions | None = None, *, format: str | None = None
) -> CaptureReader:
    """Open a capture folder with the reader for its (detected or given) format."""
    name = format or detect_format(path)
    if name not in READERS:
        raise CaptureError(f"unknown capture format {name!r}; supported: {', '.join(READERS)}")
    return READERS[name](path, options)


__all__ = [
    "READERS",
    "CaptureError",
    "CaptureOptions",
    "CaptureReader",
    "Frame",
    "SkipLog",
    "detect_format",
    "open_capture",
]
