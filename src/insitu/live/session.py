"""A live session: frames queued as they arrive, decoded, encoded and fused by one worker
thread into a volume that is meshed in chunks while scanning and stored as a normal version
when the session closes.

Back-pressure: the queue holds at most ``queue_frames`` frames; a frame arriving at a full
queue is dropped (and the client told), and features are computed on every k-th frame only,
k chosen so that encoding keeps pace with the device's frame rate. Geometry and colour are
fused from every frame that is not dropped. A frame is fused whole or not at all, so a
client that disconnects leaves a volume of whole frames; it can resume with the session id.

Every fused frame is recorded in the session's folder (:mod:`insitu.live.record`), so a
server that crashed rebuilds the session from its folder when it starts again: the recorded
frames are fused again first, in their order, before new ones.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import shutil
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from insitu.errors import CaptureError, Conflict, InsituError
from insitu.execution.base import FusedCapture
from insitu.live.mesh import LiveMesh
from insitu.live.protocol import FrameMessage, LiveSetup, decode_frame, unpack_frame
from insitu.live.record import (
    JournalEntry,
    SessionRecord,
    append_journal,
    frame_path,
    read_journal,
    write_record,
)
from insitu.live.search import LiveSearch
from insitu.models.segment import ZeroShotSegmenter
from insitu.pipeline import Timings, scene_from_volume, semantic_volume
from insitu.scene.scene import FEATURE, SEMANTIC, Scene

log = logging.getLogger("insitu.live")

Send = Callable[[dict], None]


@dataclass(frozen=True)
class LiveConfig:
    """How a server runs live sessions."""

    queue_frames: int = 4
    """Frames waiting to be fused; a frame arriving at a full queue is dropped."""
    max_feature_stride: int = 16
    """The largest k of "features on every k-th frame" the automatic choice goes to."""
    mesh_interval_s: float = 0.5
    """How often changed chunks are meshed again (viewers get deltas at this rate)."""
    stats_interval_s: float = 1.0
    """How often the device gets a ``stats`` message."""
    resume_s: float = 300.0
    """How long a session waits for its client to reconnect before it is closed into a
    version (or discarded, when nothing was fused)."""
    max_image_pixels: int | None = 2048 * 2048


@dataclass
class LiveCounts:
    received: int = 0
    fused: int = 0
    with_features: int = 0
    dropped: int = 0
    duplicates: int = 0
    errors: int = 0


class LiveSession:
    """One device streaming into one space.

    Args:
        space: the space the final version goes to.
        setup: what the device declared at open.
        opts: how frames become a version (:class:`insitu.spaces.ProcessOptions`).
        encoder: the space's encoder (loaded).
        vocabulary: the classes of the semantic channel.
        folder: the server's live folder: the session records its frames in a folder of
            its own in it (object views are chosen from them when it closes; a restarted
            server rebuilds the session from it); removed when it ends.
        session_id: rebuild the session recorded under this id in ``folder`` (its frames
            are fused again, in their order, before any new one); None: a new session.
    """

    def __init__(
        self,
        space: str,
        setup: LiveSetup,
        opts,
        encoder,
        vocabulary,
        folder: Path,
        *,
        config: LiveConfig | None = None,
        spec: str | None = None,
        weights: str | None = None,
        session_id: str | None = None,
    ) -> None:
        self.id = session_id or uuid.uuid4().hex
        self.space, self.setup, self.opts = space, setup, opts
        self.encoder, self.vocabulary = encoder, vocabulary
        self.config = config or LiveConfig()
        self.spec, self.weights = spec, weights
        self.folder = folder / self.id
        replay = read_journal(self.folder) if session_id else []
        if session_id is None:
            (self.folder / "frames").mkdir(parents=True)
            write_record(self.folder, self.record())
        self.started = time.perf_counter()
        self.segmenter = ZeroShotSegmenter(encoder, vocabulary)
        self.volume = semantic_volume(opts.fusion, encoder, self.segmenter, device=opts.device)
        self.lock = threading.RLock()
        """Held while the volume is integrated or read."""
        self.mesh = LiveMesh(self.volume, self.lock)
        self.search = LiveSearch(self)
        """Search what is fused so far (objects, and the heat map on the mesh's chunks)."""
        self.counts = LiveCounts()
        self.timings = Timings()
        self.last_pose: np.ndarray | None = None
        self.last_K: np.ndarray | None = None
        self.last_hw: tuple[int, int] | None = None
        self.last_index: int | None = None
        self.detached_at: float | None = time.monotonic()
        self.closed = False
        self.mesh_latency_s: collections.deque[float] = collections.deque(maxlen=2000)
        self._client: Send | None = None
        self._queue: collections.deque[tuple[FrameMessage, float]] = collections.deque()
        self._replay: collections.deque[JournalEntry] = collections.deque(replay)
        self._restored = threading.Event()
        """Set once the recorded frames of a rebuilt session are fused again (at once for a
        new session)."""
        if not replay:
            self._restored.set()
        self._seen: set[int] = {e.index for e in replay}
        self._fused: list[int] = []
        self._unmeshed: list[float] = []
        self._meshed = 0
        """Frames fused before the mesh's last update began (their surface is in the mesh)."""
        self._cv = threading.Condition()
        self._busy = bool(replay)  # until the recorded frames are fused again
        self._accepting = True
        self._finishing = False
        self._stop = threading.Event()
        self._since_features = math.inf
        self._stride = replay[-1].stride if replay else (setup.feature_stride or 1)
        self._ema: dict[str, float] = {}
        self._last_arrival: float | None = None
        self._scene: tuple[int, Scene] | None = None
        self._scene_lock = threading.Lock()
        self._worker = threading.Thread(target=self._work, name=f"live-{self.id[:8]}", daemon=True)
        self._ticker = threading.Thread(
            target=self._tick, name=f"live-mesh-{self.id[:8]}", daemon=True
        )
        self._worker.start()
        self._ticker.start()

    def warm_up(self) -> None:
        """Encode and segment a small blank image once, so that what a model loads on first
        use (weights, the class names' text embeddings) is loaded before frames arrive
        rather than while they are dropped."""
        blank = np.full((64, 64, 3), 128, dtype=np.uint8)
        try:
            self.segmenter.segment(blank, self.encoder.encode_image_dense(blank))
        except InsituError:  # an encoder that knows only its own images (the test oracle)
            log.debug("live %s: no warm-up for encoder %s", self.id, self.encoder.name)

    # ------------------------------------------------------------------------- clients
    def attach(self, send: Send) -> None:
        """Make ``send`` the device's channel (a reconnect replaces the previous one)."""
        with self._cv:
            self._client, self.detached_at = send, None

    def detach(self, send: Send) -> None:
        with self._cv:
            if self._client is send:
                self._client, self.detached_at = None, time.monotonic()

    def notify(self, msg: dict) -> None:
        """Send ``msg`` to the device, if one is connected."""
        self._send(msg)

    def _send(self, msg: dict) -> None:
        client = self._client
        if client is not None:
            try:
                client(msg)
            except Exception:  # a client that went away: its loss, not the session's
                log.debug("live %s: could not send %s", self.id, msg.get("type"))

    # ------------------------------------------------------------------------ arrivals
    def submit(self, data: bytes, arrival: float | None = None) -> dict | None:
        """Queue one binary frame message; returns the answer to send at once (an error,
        ``duplicate`` or ``dropped``), or None when the frame was queued (its ``fused`` or
        ``error`` message follows from the worker)."""
        arrival = time.perf_counter() if arrival is None else arrival
        try:
            msg = unpack_frame(data)
        except CaptureError as exc:
            with self._cv:
                self.counts.errors += 1
            return {"type": "error", "index": None, "error": "CaptureError", "detail": str(exc)}
        i = msg.index
        with self._cv:
            self.counts.received += 1
            if not self._accepting:
                return {
                    "type": "error",
                    "index": i,
                    "error": "Conflict",
                    "detail": "the session is closing",
                }
            if i in self._seen:
                self.counts.duplicates += 1
                return {"type": "duplicate", "index": i}
            if self._last_arrival is not None:
                self._smooth("interval", arrival - self._last_arrival)
            self._last_arrival = arrival
            if len(self._queue) >= self._queue_limit():
                self.counts.dropped += 1
                return {
                    "type": "dropped",
                    "index": i,
                    "reason": "behind",
                    "queue": len(self._queue),
                }
            self._seen.add(i)
            self._queue.append((msg, arrival))
            self._cv.notify_all()
        return None

    def _smooth(self, name: str, value: float, alpha: float = 0.2) -> None:
        old = self._ema.get(name)
        self._ema[name] = value if old is None else (1 - alpha) * old + alpha * value

    def _queue_limit(self) -> int:
        """The whole queue absorbs bursts; while fusing is slower than the device's frame
        rate, frames are let in only when at most one waits: a full queue would only add
        its length in latency to every frame (called under the condition's lock)."""
        interval, geom, enc = (self._ema.get(k) for k in ("interval", "geometry", "encode"))
        if interval is None or geom is None:
            return self.config.queue_frames
        service = geom + (enc or 0.0) / max(1, self._stride)
        return min(2, self.config.queue_frames) if service > interval else self.config.queue_frames

    @property
    def feature_stride(self) -> int:
        return self._stride

    def _choose_stride(self) -> int:
        """k for "features on every k-th frame": encoding one frame in k must fit in what
        the device's frame interval leaves after geometry (80% of it, for headroom)."""
        if self.setup.feature_stride is not None:
            return self.setup.feature_stride
        top = self.config.max_feature_stride
        if len(self._queue) > self.config.queue_frames // 2:
            return top  # behind: catch up first
        interval, geom, enc = (self._ema.get(k) for k in ("interval", "geometry", "encode"))
        if interval is None or geom is None or enc is None:
            return self._stride
        spare = 0.8 * interval - geom
        if spare <= 0:
            return top
        return int(min(top, max(1, math.ceil(enc / spare))))

    # --------------------------------------------------------------------------- worker
    def record(self) -> SessionRecord:
        """What the session's folder says of it (see :mod:`insitu.live.record`)."""
        return SessionRecord(
            id=self.id,
            space=self.space,
            setup=self.setup,
            fusion=self.opts.fusion,
            encoder=self.opts.encoder,
            vocabulary_file=self.opts.vocabulary_file,
            spec=self.spec,
            weights=self.weights,
        )

    def wait_restored(self, timeout_s: float | None = None) -> bool:
        """Wait until a rebuilt session has fused its recorded frames again."""
        return self._restored.wait(timeout_s)

    def _restore(self) -> None:
        """Fuse the recorded frames again, in their order, each with or without features as
        it was: the volume the session had (before any new frame is taken from the queue)."""
        try:
            while self._replay and not self._stop.is_set():
                entry = self._replay.popleft()
                try:
                    msg = unpack_frame(frame_path(self.folder, entry.index).read_bytes())
                    self._fuse(msg, time.perf_counter(), replay=entry)
                except Exception:  # a damaged file: the device may send the frame again
                    log.exception("live %s: recorded frame %s not fused", self.id, entry.index)
                    with self._cv:
                        self._seen.discard(entry.index)
        finally:
            self._restored.set()
            with self._cv:
                self._busy = False
                self._cv.notify_all()
        log.info("live %s: rebuilt from %d recorded frames", self.id, self.counts.fused)

    def _work(self) -> None:
        if not self._restored.is_set():
            self._restore()
        while True:
            with self._cv:
                while not self._queue and not self._stop.is_set():
                    self._cv.wait()
                if not self._queue:
                    return
                msg, arrival = self._queue.popleft()
                self._busy = True
            try:
                self._fuse(msg, arrival)
            except Exception as exc:  # a bug or a broken encoder: report, keep the session
                log.exception("live %s: frame %s failed", self.id, msg.index)
                with self._cv:
                    self._seen.discard(msg.index)
                    self.counts.errors += 1
                self._send(
                    {
                        "type": "error",
                        "index": msg.index,
                        "error": "InternalError",
                        "detail": f"frame {msg.index} could not be fused ({type(exc).__name__})",
                    }
                )
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def _fuse(self, msg: FrameMessage, arrival: float, replay: JournalEntry | None = None) -> None:
        """Decode, encode (every k-th frame) and integrate one frame, record it, tell the
        device. ``replay``: a recorded frame fused again (features as recorded; not recorded
        or answered again)."""
        i = msg.index
        t0 = time.perf_counter()
        try:
            frame = decode_frame(msg, self.setup, max_image_pixels=self.config.max_image_pixels)
        except CaptureError as exc:
            with self._cv:
                self._seen.discard(i)  # may be sent again, corrected
                self.counts.errors += 1
            self._send({"type": "error", "index": i, "error": "CaptureError", "detail": str(exc)})
            return
        self._since_features += 1
        if replay is None:
            with self._cv:
                self._stride = self._choose_stride()
            with_features = self._since_features >= self._stride
        else:
            self._stride, with_features = replay.stride, replay.features
        maps = None
        t1 = time.perf_counter()
        if with_features:
            self._since_features = 0
            fmap = self.encoder.encode_image_dense(frame.rgb)
            maps = {FEATURE: fmap, SEMANTIC: self.segmenter.segment(frame.rgb, fmap)}
        t2 = time.perf_counter()
        with self.lock:
            blocks = self.volume.integrate(frame, maps)
        t3 = time.perf_counter()
        if replay is None:
            frame_path(self.folder, i).write_bytes(msg.to_bytes())
            append_journal(self.folder, JournalEntry(i, maps is not None, self._stride))
        with self._cv:
            self.counts.fused += 1
            self.counts.received += replay is not None
            self.counts.with_features += maps is not None
            self._fused.append(i)
            self.timings.frames += 1
            self.timings.encode_s += t2 - t1
            self.timings.fuse_s += t3 - t2
            if replay is None:  # replayed frames say nothing of the device's pace
                self._unmeshed.append(arrival)
                self._smooth("geometry", (t1 - t0) + (t3 - t2) + (time.perf_counter() - t3))
                if maps is not None:
                    self._smooth("encode", t2 - t1)
            if self.last_index is None or i >= self.last_index:  # the device's newest view
                self.last_index, self.last_pose = i, frame.T_world_cam
                self.last_K, self.last_hw = frame.K_depth, frame.depth_hw
        if replay is not None:
            return
        self._send(
            {
                "type": "fused",
                "index": i,
                "features": maps is not None,
                "blocks": blocks,
                "ms": round(1000 * (time.perf_counter() - arrival), 1),
            }
        )

    def _tick(self) -> None:
        last_stats = time.monotonic()
        while not self._stop.wait(self.config.mesh_interval_s):
            self.update_mesh()
            if time.monotonic() - last_stats >= self.config.stats_interval_s:
                last_stats = time.monotonic()
                if self._client is not None:
                    self._send(self.stats())

    def update_mesh(self) -> int:
        """Mesh the chunks changed since the last update (the ticker does this every
        ``mesh_interval_s``); returns the mesh sequence number."""
        with self._cv:
            arrivals, self._unmeshed = self._unmeshed, []
            fused = self.counts.fused
        seq = self.mesh.update()
        with self._cv:
            self._meshed = max(self._meshed, fused)
        now = time.perf_counter()
        self.mesh_latency_s.extend(now - a for a in arrivals)
        return seq

    # ---------------------------------------------------------------------------- views
    def stats(self) -> dict:
        with self._cv:
            c = dataclasses.asdict(self.counts)
            queue = len(self._queue)
            meshed = self._meshed
        lat = sorted(self.mesh_latency_s)
        return {
            "type": "stats",
            **c,
            "queue": queue,
            "queue_frames": self.config.queue_frames,
            "feature_stride": self._stride,
            "mesh_seq": self.mesh.seq,
            "meshed": meshed,
            "mesh_latency_p50_ms": round(1000 * lat[len(lat) // 2], 1) if lat else None,
        }

    def status(self) -> dict:
        """What a viewer shows: counts, and where the device is (its newest frame's pose)."""
        with self._cv:
            pose = None if self.last_pose is None else np.round(self.last_pose, 6).tolist()
            K = (
                None
                if self.last_K is None
                else [float(self.last_K[i]) for i in ((0, 0), (1, 1), (0, 2), (1, 2))]
            )
            hw = self.last_hw
        return {
            "session": self.id,
            "space": self.space,
            "connected": self._client is not None,
            "rebuilding": not self._restored.is_set(),
            "last_index": self.last_index,
            "pose": pose,
            "K_depth": K,
            "depth_size": None if hw is None else [hw[1], hw[0]],
            "voxel_size_m": self.opts.fusion.voxel_size_m,
            "encoder": self.encoder.name,
            **{k: v for k, v in self.stats().items() if k != "type"},
        }

    def scene(self) -> Scene:
        """The scene (mesh, objects) of what is fused so far; built again only when frames
        were fused since the last call. Fusion goes on while it is built (from a copy)."""
        return self.scene_fused()[1]

    def scene_fused(self) -> tuple[int, Scene]:
        """(frames fused into it, :meth:`scene`)."""
        with self._scene_lock:
            with self.lock:
                n = self.counts.fused
                if self._scene is not None and self._scene[0] == n:
                    return self._scene
                if n == 0:
                    raise Conflict(f"the live session of {self.space!r} has fused no frame yet")
                snapshot = self.volume.to(self.volume.device)
            scene = scene_from_volume(
                snapshot, self.vocabulary, encoder_name=self.encoder.name, config=self.opts.scene
            )
            self._scene = (n, scene)
            return self._scene

    # ----------------------------------------------------------------------------- end
    def drain(self, timeout_s: float | None = None) -> bool:
        """Wait until every queued frame is fused; False on timeout."""
        with self._cv:
            return self._cv.wait_for(lambda: not self._queue and not self._busy, timeout_s)

    def stop(self) -> None:
        """Stop taking frames, fuse what is queued, stop the threads."""
        with self._cv:
            self._accepting = False
        self.drain()
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        self._worker.join()
        self._ticker.join()
        self.update_mesh()

    def finish(self, store):
        """Close the session into the next version of its space, through the same path an
        upload's processing takes (:func:`insitu.spaces.store_fused`); returns the version.

        Raises:
            Conflict: no frame was fused.
        """
        from insitu.spaces.process import store_fused, view_sample

        with self._cv:
            if self._finishing:
                raise Conflict(f"the live session of {self.space!r} is already closing")
            self._finishing = True
        self.stop()
        if self.counts.fused == 0:
            self.discard()
            raise Conflict(f"the live session of {self.space!r} fused no frame: no version made")
        fused = FusedCapture(
            volume=self.volume,
            timings=self.timings,
            encoder_name=self.encoder.name,
            feature_dim=self.encoder.dim,
            format_name="live",
            frames_skipped=self.counts.dropped + self.counts.errors,
        )
        self.timings.extra["live"] = {
            "feature_stride": self._stride,
            "frames_with_features": self.counts.with_features,
            "dropped": self.counts.dropped,
        }
        order = sorted(self._fused)

        def view_frames():
            picks = [order[k] for k in view_sample(len(order))]
            return (self._recorded(i) for i in picks)  # one at a time, as they are used

        opts = dataclasses.replace(self.opts, keep_volume=self.setup.keep_volume)
        try:
            return store_fused(
                store,
                self.space,
                fused,
                opts,
                self.vocabulary,
                encoder=self.encoder,
                view_frames=view_frames,
                capture_name=f"live-{self.id[:8]}",
                capture_path=f"live:{self.id}",
                spec=self.spec,
                weights=self.weights,
                started=self.started,
            )
        finally:
            self.discard()

    def _recorded(self, index: int):
        data = frame_path(self.folder, index).read_bytes()
        return decode_frame(unpack_frame(data), self.setup)

    def discard(self) -> None:
        """End the session without a version (its frames are deleted)."""
        if not self._stop.is_set():
            with self._cv:
                self._accepting = False
                self._queue.clear()
            self._stop.set()
            with self._cv:
                self._cv.notify_all()
        self.closed = True
        shutil.rmtree(self.folder, ignore_errors=True)
