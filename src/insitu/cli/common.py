"""Flags shared by every command that reads a capture."""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator

from insitu.capture import READERS, CaptureOptions, CaptureReader, open_capture
from insitu.errors import ConfigError


def _four_floats(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected fx,fy,cx,cy numbers, got {text!r}") from None
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"expected 4 numbers fx,fy,cx,cy, got {len(values)}")
    return values  # type: ignore[return-value]


def add_capture_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("capture", help="capture folder (format auto-detected)")
    g = parser.add_argument_group("capture options")
    g.add_argument("--format", choices=sorted(READERS), help="capture format (default: detect)")
    g.add_argument("--stride", type=int, default=1, metavar="N", help="use every N-th frame")
    g.add_argument("--max-frames", type=int, metavar="N", help="use at most N frames")
    g.add_argument("--max-depth", type=float, metavar="M", help="ignore depth beyond M metres")
    g.add_argument(
        "--min-confidence",
        type=int,
        default=1,
        metavar="C",
        help="drop depth pixels with confidence below C (ARKit 0/1/2; default 1)",
    )
    g.add_argument(
        "--color-scale",
        type=float,
        default=1.0,
        metavar="S",
        help="resize colour images by S (depth keeps its own resolution)",
    )
    g.add_argument(
        "--intrinsics",
        type=_four_floats,
        metavar="FX,FY,CX,CY",
        help="depth intrinsics for formats whose files have none (TUM)",
    )
    g.add_argument(
        "--color-intrinsics",
        type=_four_floats,
        metavar="FX,FY,CX,CY",
        help="colour-camera intrinsics when colour is not registered to depth",
    )


FLAG_OF_FIELD = {
    "stride": "--stride",
    "max_frames": "--max-frames",
    "max_depth_m": "--max-depth",
    "min_confidence": "--min-confidence",
    "color_scale": "--color-scale",
    "intrinsics": "--intrinsics",
    "color_intrinsics": "--color-intrinsics",
    "voxel_size_m": "--voxel",
    "trunc_voxels": "--trunc",
    "depth_max_m": "--max-depth",
}
"""The flag that sets each option field (CaptureOptions, FusionConfig), for error messages."""


@contextlib.contextmanager
def flag_errors() -> Iterator[None]:
    """Inside, a ConfigError that starts with an option's field name (``voxel_size_m must be
    ...``) is re-raised naming the flag the user typed (``--voxel must be ...``)."""
    try:
        yield
    except ConfigError as exc:
        text = str(exc)
        field = text.split(" ", 1)[0].rstrip(":,")
        if field not in FLAG_OF_FIELD:
            raise
        raise ConfigError(FLAG_OF_FIELD[field] + text[len(field) :]) from None


def capture_options(args: argparse.Namespace) -> CaptureOptions:
    with flag_errors():
        try:
            return CaptureOptions(
                stride=args.stride,
                max_frames=args.max_frames,
                max_depth_m=args.max_depth,
                min_confidence=args.min_confidence,
                color_scale=args.color_scale,
                intrinsics=args.intrinsics,
                color_intrinsics=args.color_intrinsics,
            )
        except (TypeError, ValueError) as exc:
            raise ConfigError(str(exc)) from None


def open_from_args(args: argparse.Namespace) -> CaptureReader:
    return open_capture(args.capture, capture_options(args), format=args.format)
