"""``insitu batch FILE.yaml``: many captures into many spaces, on one backend."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from insitu.cli.space_cmds import add_data_argument
from insitu.store import Store


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "batch",
        help="process the captures listed in a YAML file into their spaces (see insitu.batch)",
        description="Process every capture a YAML batch file lists into its space, locally or "
        "on a Ray cluster. A capture that fails is reported and the others go on. The file's "
        "format is documented in the README (Scale-out) and in insitu.batch.",
    )
    p.add_argument("file", type=Path, help="batch file (.yaml)")
    add_data_argument(p)
    p.add_argument("--address", help="Ray cluster address (overrides the file's)")
    p.add_argument("--summary", type=Path, help="also write the summary as JSON to this file")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run_batch_cmd)


def run_batch_cmd(args: argparse.Namespace) -> int:
    from insitu.batch import load_batch, run_batch, summary_table
    from insitu.execution import make_backend

    spec = load_batch(args.file)  # every entry checked before anything runs
    store = Store(args.data or spec.data)
    address = args.address or spec.address
    print(
        f"batch {spec.path}: {len(spec.jobs)} captures on the {spec.backend} backend"
        + (f" at {address}" if spec.backend == "ray" and address else "")
        + f", data in {store.data_dir}"
    )
    if spec.backend == "local" and spec.backend_options():
        print("note: workers and shard_frames apply to the ray backend only; ignored")
    options = spec.backend_options() if spec.backend == "ray" else {}
    with make_backend(
        spec.backend, address=address if spec.backend == "ray" else None, **options
    ) as backend:
        results = run_batch(store, spec.jobs, backend, progress=not args.no_progress)
    print(summary_table(results))
    if args.summary:
        args.summary.write_text(json.dumps([r.to_dict() for r in results], indent=2))
    return 0 if all(r.ok for r in results) else 1
