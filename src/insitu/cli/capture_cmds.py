"""``insitu info``: what a capture folder holds; ``insitu calibrate``: fit its colour camera."""

from __future__ import annotations

import argparse
import dataclasses
import json

from insitu.cli.common import add_capture_arguments, capture_options, open_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="print what was detected in a capture folder")
    add_capture_arguments(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument(
        "--no-check",
        action="store_true",
        help="skip checking the colour camera against the depth edges (reads a few frames)",
    )
    p.set_defaults(func=run_info)

    c = sub.add_parser(
        "calibrate",
        help="fit the colour camera's intrinsics to the depth edges and write them into the "
        "capture (for captures whose colour is not registered to depth)",
        description="Fits fx, fy, cx, cy of the colour camera so that depth discontinuities "
        "fall on colour edges, over a few frames, and writes them to the capture's colour "
        "intrinsics file (7-Scenes: color-intrinsics.txt), which every command then uses. "
        "A registered capture is left as it is.",
    )
    add_capture_arguments(c)
    c.add_argument(
        "--frames", type=int, default=6, metavar="N", help="frames to fit on (default 6)"
    )
    c.add_argument("--dry-run", action="store_true", help="fit and report, write nothing")
    c.add_argument("--force", action="store_true", help="replace an existing intrinsics file")
    c.set_defaults(func=run_calibrate)


def run_info(args: argparse.Namespace) -> int:
    reader = open_from_args(args)
    info = reader.info()
    if not args.no_check and len(reader):
        from insitu.capture.calibration import check_color_registration

        fit = check_color_registration(reader)
        info |= {"registered": fit.registered, "color_check": fit.summary()}
        if fit.registered is False:
            info["color_fix"] = _fix_hint(reader, fit)
        if args.json:
            info["color_check"] = fit.to_dict()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    width = max(len(k) for k in info)
    for key, value in info.items():
        print(f"{key:<{width}}  {value}")
    return 0


def _fix_hint(reader, fit) -> str:
    fx, fy, cx, cy = fit.fitted
    flag = f"--color-intrinsics {fx:g},{fy:g},{cx:g},{cy:g}"
    if reader.color_intrinsics_file is None:
        return f"pass {flag}"
    return f"run insitu calibrate {reader.path} (writes {reader.color_intrinsics_file}), or pass {flag}"


def run_calibrate(args: argparse.Namespace) -> int:
    from insitu.capture import open_capture
    from insitu.capture.calibration import check_color_registration, write_color_intrinsics
    from insitu.errors import ConfigError

    if args.frames < 1:
        raise ConfigError(f"--frames must be >= 1, got {args.frames}")
    # At the stored resolution: that is what the intrinsics file describes.
    options = dataclasses.replace(capture_options(args), color_scale=1.0)
    reader = open_capture(args.capture, options, format=args.format)
    fit = check_color_registration(reader, frames=args.frames)
    print(fit.summary())
    if fit.registered is None:
        return 1
    if fit.registered:
        print("nothing to write: the colour intrinsics the capture gives fit its data")
        return 0
    fx, fy, cx, cy = fit.fitted
    if args.dry_run:
        print(f"fitted colour intrinsics {fx:g},{fy:g},{cx:g},{cy:g} (--dry-run: nothing written)")
        return 0
    path = write_color_intrinsics(reader, fit.K_fit, overwrite=args.force)
    print(f"wrote colour intrinsics {fx:g},{fy:g},{cx:g},{cy:g} -> {path}")
    return 0
