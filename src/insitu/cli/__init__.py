"""The ``insitu`` command line: thin wrappers that parse input, call the library, print.

Each command group lives in its own module with a ``register(subparsers)`` function; the
module list below is the whole registry.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from importlib import import_module

from insitu.errors import InsituError
from insitu.threads import apply_thread_budget

# Modules under insitu.cli that each add one or more sub-commands.
COMMAND_MODULES = [
    "insitu.cli.capture_cmds",
    "insitu.cli.model_cmds",
    "insitu.cli.fuse_cmd",
    "insitu.cli.demo_cmds",
    "insitu.cli.space_cmds",
    "insitu.cli.batch_cmd",
    "insitu.cli.serve_cmd",
    "insitu.cli.learn_cmds",
    "insitu.cli.export_cmd",
    "insitu.cli.stream_cmd",
]


class _VersionAction(argparse.Action):
    """``--version``, with the version looked up only when asked for."""

    def __init__(self, option_strings, dest, **kwargs) -> None:
        super().__init__(option_strings, dest, nargs=0, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        import insitu

        print(f"insitu {insitu.__version__}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="insitu",
        description="RGB-D scans to searchable, versioned virtual twins.",
    )
    parser.add_argument("--version", action=_VersionAction, help="show the version and exit")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument(
        "--threads",
        type=int,
        metavar="N",
        help="CPU threads for torch, numba and BLAS (default: $INSITU_THREADS, else the CPUs "
        "this process may use: affinity and cgroup quota)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        apply_thread_budget(args.threads)
        return int(args.func(args) or 0)
    except InsituError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stdout = open(os.devnull, "w")
        return 0


if __name__ == "__main__":
    sys.exit(main())
