"""The reference live client: any capture replayed at sensor rate as a device would stream
it (``insitu stream``), and the frame encoding a device app implements (see
docs/live-protocol.md)."""

from __future__ import annotations

import io
import json
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from PIL import Image

from insitu.capture.frame import Frame
from insitu.capture.prefetch import prefetched
from insitu.live.protocol import LiveSetup, pack_frame


def setup_for(
    frame: Frame, *, feature_stride: int | None = None, keep_volume: bool = False
) -> LiveSetup:
    """The ``open`` declaration of a camera like ``frame``'s (OpenCV axes, millimetre depth)."""
    K, Kc = frame.K_depth, frame.K_color
    return LiveSetup(
        pose_convention="opencv",
        K_depth=(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])),
        K_color=(float(Kc[0, 0]), float(Kc[1, 1]), float(Kc[0, 2]), float(Kc[1, 2])),
        T_color_depth=None
        if np.allclose(frame.T_color_depth, np.eye(4))
        else tuple(float(x) for x in np.ravel(frame.T_color_depth)),
        depth_scale=1000.0,
        feature_stride=feature_stride,
        keep_volume=keep_volume,
    )


def encode_frame(
    frame: Frame, *, index: int | None = None, color_format: str = "jpeg", jpeg_quality: int = 90
) -> bytes:
    """One binary frame message: colour as JPEG (or lossless PNG), depth as a 16-bit PNG of
    millimetres, the camera-to-world pose in OpenCV axes, the frame's own intrinsics."""
    buf = io.BytesIO()
    if color_format == "jpeg":
        Image.fromarray(frame.rgb).save(buf, format="JPEG", quality=jpeg_quality)
    else:
        Image.fromarray(frame.rgb).save(buf, format="PNG", compress_level=1)
    color = buf.getvalue()
    mm = np.rint(frame.depth.astype(np.float64) * 1000.0)
    mm = np.where((mm > 0) & (mm < 65535), mm, 0).astype(np.uint16)
    buf = io.BytesIO()
    Image.fromarray(mm).save(buf, format="PNG", compress_level=1)
    K, Kc = frame.K_depth, frame.K_color
    header = {
        "index": frame.index if index is None else index,
        "timestamp": float(frame.timestamp),
        "pose": [float(x) for x in np.ravel(frame.T_world_cam)],
        "K_depth": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
        "K_color": [float(Kc[0, 0]), float(Kc[1, 1]), float(Kc[0, 2]), float(Kc[1, 2])],
        "color": {"format": color_format},
        "depth": {"format": "png", "scale": 1000.0},
    }
    if frame.name:
        header["name"] = frame.name
    return pack_frame(header, color, buf.getvalue())


@dataclass
class StreamReport:
    """What a replay saw: frames sent, fused, dropped, refused, and latencies."""

    sent: int = 0
    fused: int = 0
    with_features: int = 0
    dropped: int = 0
    duplicates: int = 0
    errors: list[str] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    """Per fused frame: from sending it to its ``fused`` message."""
    seconds: float = 0.0
    session: str | None = None
    version: str | None = None
    last_stats: dict | None = None

    def summary(self) -> str:
        lat = sorted(self.latency_ms)
        p = (
            (lambda q: f"{lat[min(len(lat) - 1, int(q * len(lat)))]:.0f}")
            if lat
            else (lambda q: "-")
        )
        lines = [
            f"sent {self.sent} frames in {self.seconds:.1f} s ({self.sent / max(self.seconds, 1e-9):.1f}/s): "
            f"fused {self.fused} ({self.with_features} with features), dropped {self.dropped}, "
            f"refused {len(self.errors)}, duplicates {self.duplicates}",
            f"latency send -> fused: p50 {p(0.5)} ms, p90 {p(0.9)} ms",
        ]
        if self.last_stats and self.last_stats.get("mesh_latency_p50_ms") is not None:
            lines.append(
                f"arrival -> mesh delta (server): p50 {self.last_stats['mesh_latency_p50_ms']:.0f} ms"
            )
        if self.version:
            lines.append(f"closed into version {self.version}")
        lines += [f"  refused: {e}" for e in self.errors[:5]]
        return "\n".join(lines)


def stream_frames(
    frames: Iterable[Frame],
    url: str,
    *,
    token: str | None = None,
    fps: float = 15.0,
    color_format: str = "jpeg",
    feature_stride: int | None = None,
    keep_volume: bool = False,
    close: bool = True,
    connect=None,
) -> StreamReport:
    """Stream ``frames`` to the live endpoint ``url`` (``ws://host:port/api/v1/spaces/S/live/stream``)
    at ``fps`` (0: as fast as the socket takes them), then close the session into a version
    (``close``). ``connect(url, headers)``: the WebSocket opener (default: the ``websockets``
    package's synchronous client); it returns a context manager with ``send`` and ``recv``.
    Every frame's answer is awaited before the session is closed or left open."""
    if connect is None:
        from websockets.sync.client import connect as ws_connect

        def connect(u, headers):
            return ws_connect(u, additional_headers=headers, max_size=None)

    headers = {"Authorization": f"Bearer {token}"} if token else {}
    report = StreamReport()
    it = iter(frames)
    first = next(it, None)
    if first is None:
        return report
    with connect(url, headers) as ws:
        _stream(ws, first, it, report, fps, color_format, feature_stride, keep_volume, close)
    return report


def _stream(ws, first, rest, report, fps, color_format, feature_stride, keep_volume, close):
    sent_at: dict[int, float] = {}
    answered = threading.Condition()
    done = threading.Event()

    def receive() -> None:
        while True:
            try:
                msg = json.loads(ws.recv())
            except Exception:  # the socket closed
                break
            kind = msg.get("type")
            with answered:
                if kind == "fused":
                    report.fused += 1
                    report.with_features += bool(msg.get("features"))
                    t = sent_at.pop(msg["index"], None)
                    if t is not None:
                        report.latency_ms.append(1000 * (time.perf_counter() - t))
                elif kind == "dropped":
                    report.dropped += 1
                elif kind == "duplicate":
                    report.duplicates += 1
                elif kind == "error":
                    report.errors.append(f"frame {msg.get('index')}: {msg.get('detail')}")
                elif kind == "stats":
                    report.last_stats = msg
                elif kind == "closed":
                    report.version = msg.get("version")
                answered.notify_all()
            if kind == "closed":
                break
        done.set()

    setup = setup_for(first, feature_stride=feature_stride, keep_volume=keep_volume)
    ws.send(json.dumps(setup.to_message()))
    hello = json.loads(ws.recv())
    if hello.get("type") != "session":
        raise ConnectionError(f"the server refused the session: {hello.get('detail', hello)}")
    report.session = hello["session"]
    reader = threading.Thread(target=receive, daemon=True)
    reader.start()
    # Frames are read and encoded a few ahead on another thread, so that sending keeps the
    # sensor's pace while the next ones are prepared (at normal priority: the sender's pace
    # depends on them).
    encoded = ((f.index, encode_frame(f, color_format=color_format)) for f in _chain(first, rest))
    t0 = time.perf_counter()
    period = 1.0 / fps if fps > 0 else 0.0
    k = 0
    for index, data in prefetched(encoded, 8, low_priority=False):
        wait = t0 + k * period - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        with answered:
            sent_at[index] = time.perf_counter()
        ws.send(data)
        report.sent += 1
        k += 1
    report.seconds = time.perf_counter() - t0

    def all_answered() -> bool:
        n = report.fused + report.dropped + report.duplicates + len(report.errors)
        return n >= report.sent or done.is_set()

    with answered:
        answered.wait_for(all_answered, 600)
    if close:
        ws.send(json.dumps({"type": "close"}))
        done.wait(600)


def _chain(first, rest):
    yield first
    yield from rest
