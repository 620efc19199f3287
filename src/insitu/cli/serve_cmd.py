"""``insitu serve``: the HTTP API (FastAPI app run by uvicorn)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger("insitu.server")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="serve spaces over HTTP (API under /api/v1, docs at /api/v1/docs)",
        description="Serve the data directory's spaces over HTTP. Every flag has an "
        "environment variable INSITU_<NAME> (e.g. INSITU_TOKEN, INSITU_CORS_ORIGINS); flags win.",
    )
    p.add_argument(
        "--data",
        type=Path,
        help="data directory (default: $INSITU_DATA, else the user data folder)",
    )
    p.add_argument("--host", help="interface to bind (default 127.0.0.1; 0.0.0.0 = all, warned)")
    p.add_argument("--port", type=int, help="TCP port (default 3291)")
    p.add_argument("--token-file", type=Path, help="bearer token file (default DATA/.server/token)")
    p.add_argument(
        "--cors", action="append", metavar="ORIGIN", help="allow this origin by CORS (repeatable)"
    )
    p.add_argument("--encoder", help="encoder spec for processing uploads (default bridge)")
    p.add_argument("--device", help="torch device (default: CUDA when present)")
    p.add_argument("--voxel", type=float, help="default voxel size in metres (default 0.04)")
    p.add_argument("--vocabulary", help="class list file (default: the 133 COCO-panoptic classes)")
    p.add_argument("--workers", type=int, help="background jobs at a time (default 1)")
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        help="where processing jobs fuse: local (default) or ray (a Ray cluster)",
    )
    p.add_argument("--address", help="with --backend ray: the cluster (default: a local one)")
    p.add_argument("--ray-workers", type=int, help="with --backend ray: encoder workers")
    p.add_argument("--max-upload-mb", type=int, help="largest capture archive (default 4096)")
    p.add_argument(
        "--demo",
        action="store_true",
        default=None,
        help="create the space 'demo' from the synthetic room on first start",
    )
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    p.set_defaults(func=run_serve)


def settings_from_args(args: argparse.Namespace):
    """Environment settings overridden by the flags that were given."""
    from insitu.server.settings import MiB, ServerSettings

    given = {
        "data": args.data,
        "host": args.host,
        "port": args.port,
        "token_file": args.token_file,
        "cors_origins": args.cors,
        "encoder": args.encoder,
        "device": args.device,
        "voxel_size_m": args.voxel,
        "vocabulary_file": args.vocabulary,
        "workers": args.workers,
        "backend": args.backend,
        "ray_address": args.address,
        "ray_workers": args.ray_workers,
        "max_upload_bytes": None if args.max_upload_mb is None else args.max_upload_mb * MiB,
        "demo": args.demo,
    }
    return ServerSettings(**{k: v for k, v in given.items() if v is not None})


def run_serve(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from insitu.errors import ConfigError
    from insitu.server import bind_warning, create_app

    try:
        settings = settings_from_args(args)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"invalid server settings: {problems}") from None
    warning = bind_warning(settings.host)
    if warning:
        log.warning(warning)
    app = create_app(settings)
    host = f"[{settings.host}]" if ":" in settings.host else settings.host
    url = f"http://{host}:{settings.port}"
    log.info("insitu viewer on %s/ , API on %s/api/v1 (docs: %s/api/v1/docs), data %s",
             url, url, url, settings.data_dir)  # fmt: skip
    # `insitu query` on this machine asks this server instead of loading a model itself.
    from insitu.cli import local_server

    here = "127.0.0.1" if settings.host in ("0.0.0.0", "::", "") else host
    local_server.announce(settings.data_dir, f"http://{here}:{settings.port}", settings.token_path)
    try:
        uvicorn.run(app, host=settings.host, port=settings.port, log_level=args.log_level,
                    access_log=args.log_level == "debug")  # fmt: skip
    finally:
        local_server.withdraw(settings.data_dir)
    return 0
