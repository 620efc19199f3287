"""``insitu stream``: replay a capture to a server's live endpoint at sensor rate, as a
device would stream it (every capture format becomes a live source)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

from insitu.cli.common import add_capture_arguments
from insitu.errors import ConfigError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "stream",
        help="replay a capture to a server's live session at sensor rate; reports frames "
        "sent, fused, dropped and the latency",
    )
    add_capture_arguments(p)
    p.add_argument(
        "--to",
        required=True,
        metavar="URL",
        help="the space on the server: http://HOST:PORT/api/v1/spaces/NAME (or the "
        "ws:// .../live/stream URL itself)",
    )
    p.add_argument(
        "--fps",
        type=float,
        default=15.0,
        help="frames per second (0: as fast as possible; default 15)",
    )
    p.add_argument(
        "--token",
        help="bearer token (default: $INSITU_TOKEN, else the local server's token file)",
    )
    p.add_argument("--token-file", type=Path, help="read the token from this file")
    p.add_argument(
        "--color",
        choices=("jpeg", "png"),
        default="jpeg",
        help="colour encoding on the wire (png: lossless, larger; default jpeg)",
    )
    p.add_argument(
        "--feature-stride",
        type=int,
        metavar="K",
        help="features on every K-th frame (default: the server chooses from its speed)",
    )
    p.add_argument(
        "--keep-volume", action="store_true", help="keep the fused volume in the version"
    )
    p.add_argument(
        "--no-close",
        action="store_true",
        help="leave the session open at the end (close it from the viewer or the API)",
    )
    p.set_defaults(func=run_stream)


def stream_url(to: str) -> str:
    """The WebSocket URL of a space's live stream, from the space's HTTP(S) or WS URL."""
    parts = urlsplit(to)
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None or not parts.netloc:
        raise ConfigError(f"--to: expected http(s)://HOST:PORT/api/v1/spaces/NAME, got {to!r}")
    path = parts.path.rstrip("/")
    if not path.endswith("/live/stream"):
        if "/spaces/" not in path:
            raise ConfigError(
                f"--to: the URL must name a space (.../api/v1/spaces/NAME), got {to!r}"
            )
        path += "/live/stream"
    return urlunsplit((scheme, parts.netloc, path, parts.query, ""))


def _token(args: argparse.Namespace) -> str | None:
    if args.token:
        return args.token
    if args.token_file is not None:
        return args.token_file.read_text().strip()
    if os.environ.get("INSITU_TOKEN"):
        return os.environ["INSITU_TOKEN"]
    from insitu.server.settings import ServerSettings

    path = ServerSettings().token_path
    return path.read_text().strip() if path.is_file() else None


def run_stream(args: argparse.Namespace) -> int:
    # Imported here: capture reading loads numpy and PIL, `insitu --help` must not wait.
    from insitu.cli.common import open_from_args
    from insitu.live.client import stream_frames

    url = stream_url(args.to)
    if args.fps < 0:
        raise ConfigError(f"--fps must be >= 0, got {args.fps}")
    reader = open_from_args(args)
    print(
        f"streaming {len(reader)} frames of {reader.path.name} ({reader.format_name}) to {url} at {args.fps:g} fps"
    )
    try:
        report = stream_frames(
            reader,
            url,
            token=_token(args),
            fps=args.fps,
            color_format=args.color,
            feature_stride=args.feature_stride,
            keep_volume=args.keep_volume,
            close=not args.no_close,
        )
    except (OSError, ConnectionError) as exc:
        raise ConfigError(f"{url}: {exc}") from None
    except Exception as exc:  # the websockets client's refusals (401/403 handshake, ...)
        if type(exc).__module__.startswith("websockets"):
            raise ConfigError(f"{url}: {exc}") from None
        raise
    print(report.summary())
    if report.session and args.no_close:
        print(f"session {report.session} left open")
    return 0 if report.fused else 1
