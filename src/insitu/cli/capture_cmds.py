"""``insitu info``: what a capture folder holds."""

from __future__ import annotations

import argparse
import json

from insitu.cli.common import add_capture_arguments, open_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="print what was detected in a capture folder")
    add_capture_arguments(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run_info)


def run_info(args: argparse.Namespace) -> int:
    reader = open_from_args(args)
    info = reader.info()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    width = max(len(k) for k in info)
    for key, value in info.items():
        print(f"{key:<{width}}  {value}")
    return 0
