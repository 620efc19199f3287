"""Launcher of a live server for tests and the load benchmark: the app with the test-only
oracle encoder (made from the given synthetic captures), run by uvicorn on 127.0.0.1.

    python tests/server/live_server.py --data DIR --captures A,B --vocabulary F \\
        (--fd N | --port P) [--encode-delay S] [--slow-actions S]

``--fd`` serves on an already bound socket inherited from the parent (no port race).
``--encode-delay`` spends that long before each frame is encoded (a job long enough to kill or
cancel; ``--busy``: computing on the CPU, like a real encoder, instead of asleep);
``--minilm-text`` embeds query texts with MiniLM (the default text model) instead of the
oracle's hashes. ``--slow-actions`` sleeps before storing an action whose name starts with ``slow-`` (a user
action long enough to kill in the middle). ``--kill-at POINT`` makes the server SIGKILL itself
at one of :data:`KILL_POINTS` (crash consistency at every step of an upload and an action).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import uvicorn
from server_helpers import TOKEN, MiniLMOracle, SlowEncoder

from insitu.server import ServerSettings, create_app
from insitu.store import Store
from insitu.synth.oracle import OracleEncoder


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _kill_before(module, name: str, *, when=lambda *a, **k: True, nth: int = 1) -> None:
    """Replace ``module.name`` by a wrapper that SIGKILLs the process on its ``nth`` call
    for which ``when(*args, **kwargs)`` holds."""
    original, seen = getattr(module, name), [0]

    def wrapper(*args, **kwargs):
        if when(*args, **kwargs):
            seen[0] += 1
            if seen[0] == nth:
                _die()
        return original(*args, **kwargs)

    setattr(module, name, wrapper)


def _kill_after(module, name: str, *, when=lambda *a, **k: True) -> None:
    original = getattr(module, name)

    def wrapper(*args, **kwargs):
        out = original(*args, **kwargs)
        if when(*args, **kwargs):
            _die()
        return out

    setattr(module, name, wrapper)


def install_kill_point(point: str, encoder) -> None:
    import insitu.server.archive as archive
    import insitu.server.jobs as jobs
    import insitu.server.routers.versions as versions
    import insitu.server.uploads as uploads
    import insitu.spaces.process as spaces
    import insitu.store.store as store_mod
    from insitu.store import _versions

    if point == "extract":  # the upload half extracted
        _kill_before(archive, "_copy", nth=3)
    elif point == "check":  # the upload's frames being read
        _kill_before(uploads, "check_camera", nth=2)
    elif point == "queued":  # the job recorded, not started
        _kill_before(jobs.JobRunner, "_execute")
    elif point == "fuse":  # in the middle of fusion
        _kill_before(type(encoder), "encode_image_dense", nth=3)
    elif point == "views":  # the scene built, its object views being encoded
        _kill_before(spaces, "describe_objects")
    elif point == "save":  # the draft version's files written, not published
        _kill_after(spaces, "save_scene")
    elif point == "manifest":  # the manifest written, the folder not yet renamed
        _kill_after(store_mod, "write_json", when=lambda *a, what="", **k: what == "manifest")
    elif point == "commit":  # the folder renamed into place, the index not committed
        _kill_before(_versions, "insert_version")
    elif point == "done":  # the version committed, the job not yet marked done
        _kill_before(Store, "update_job", when=lambda self, job_id, **k: k.get("state") == "done")
    elif point == "cleanup":  # the job done, its upload not yet removed
        _kill_before(versions, "remove_upload")
    elif point == "label":  # a user action in flight
        _kill_before(Store, "add_label")
    else:
        raise SystemExit(f"unknown kill point {point!r}; known: {', '.join(KILL_POINTS)}")


KILL_POINTS = (
    "extract",
    "check",
    "queued",
    "fuse",
    "views",
    "save",
    "manifest",
    "commit",
    "done",
    "cleanup",
    "label",
)
"""Where ``--kill-at`` can kill the server, in the order an upload (then an action) passes."""


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--data", required=True)
    p.add_argument("--captures", required=True, help="comma-separated synthetic captures")
    p.add_argument("--vocabulary", required=True)
    p.add_argument("--fd", type=int)
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--voxel", type=float, default=0.08)
    p.add_argument("--dim", type=int, default=16, help="feature width of the oracle")
    p.add_argument("--encode-delay", type=float, default=0.0)
    p.add_argument("--busy", action="store_true", help="spend the delay computing, not asleep")
    p.add_argument("--slow-actions", type=float, default=0.0)
    p.add_argument("--kill-at", choices=KILL_POINTS)
    p.add_argument(
        "--minilm-text",
        action="store_true",
        help="embed query texts with the default text model (MiniLM), as real encoders do",
    )
    args = p.parse_args()

    oracle = OracleEncoder(args.captures.split(","), dim=args.dim)
    if args.minilm_text:
        oracle = MiniLMOracle(oracle)
    encoder = (
        SlowEncoder(oracle, args.encode_delay, busy=args.busy) if args.encode_delay else oracle
    )
    if args.slow_actions:
        original = Store.add_label

        def slow_add_label(self, space, version, action, payload):
            if str(payload.get("name") or "").startswith("slow-"):
                time.sleep(args.slow_actions)
            return original(self, space, version, action, payload)

        Store.add_label = slow_add_label
    if args.kill_at:
        install_kill_point(args.kill_at, oracle)
    settings = ServerSettings(
        data=args.data,
        token=TOKEN,
        encoder=OracleEncoder.name,
        vocabulary_file=args.vocabulary,
        voxel_size_m=args.voxel,
        sse_interval_s=0.05,
    )
    app = create_app(settings, encoder_factory=lambda _spec: encoder)
    config = {"fd": args.fd} if args.fd is not None else {"host": "127.0.0.1", "port": args.port}
    uvicorn.run(app, log_level="warning", **config)


if __name__ == "__main__":
    main()
