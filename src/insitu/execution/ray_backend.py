"""Fusion sharded over a Ray cluster, reduced exactly by addition.

The driver (this process) plans contiguous shards of the capture's frames and hands them to
a pool of worker actors. Each actor loads the encoder once (on a GPU when the cluster has
them), reads its frames from the capture path (which every node must see), fuses them into
a partial volume and returns it through Ray's object store. Partials are added pairwise as
soon as two are ready (a streamed tree reduction running on the workers), and the driver
keeps a bounded number of tasks in flight, so partials never pile up: peak memory is a few
partials, not one per shard. The driver fetches only the last one.

Ray is an optional dependency (``pip install 'insitu[ray]'``); nothing here imports it until
a :class:`RayBackend` is made.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from insitu.capture import CaptureOptions, open_capture
from insitu.defaults import DEFAULT_SHARD_FRAMES
from insitu.errors import ConfigError, InsituError, describe
from insitu.execution.base import FusedCapture, ShardError
from insitu.execution.shards import Partial, Shard, ShardFuser, ShardReport, plan_shards
from insitu.fusion import FusionConfig, Volume
from insitu.models.vocabulary import Vocabulary
from insitu.pipeline import ProgressFn, Timings

log = logging.getLogger(__name__)


def import_ray():
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "the ray backend needs Ray: pip install 'insitu[ray]' (on the driver and on "
            "every node of the cluster)"
        ) from None
    return ray


def check_reachable(address: str, timeout_s: float = 10.0) -> None:
    """Fail fast on a ``host:port`` or ``ray://host:port`` nobody listens on (``ray.init``
    would keep retrying for minutes). ``auto`` and other forms are left to Ray."""
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ConnectionError(f"nothing answers at {hostport} ({exc.strerror or exc})") from None


class FuseWorker:
    """The body of one Ray actor: one encoder, loaded once, fusing shards and merging partials.

    ``device`` None picks the GPU Ray assigned to this actor, else the CPU.
    """

    def __init__(
        self,
        encoder_spec: str,
        vocabulary: Vocabulary,
        *,
        device: str | None,
        cache_dir: str | None,
        threads: int,
    ) -> None:
        import torch

        from insitu.models.registry import load_encoder
        from insitu.threads import apply_thread_budget

        apply_thread_budget(threads)
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = device
        self.fuser: ShardFuser | None = None
        self.error: str | None = None
        try:
            encoder = load_encoder(encoder_spec, device=device, cache_dir=cache_dir)
            self.fuser = ShardFuser(encoder, vocabulary, device=device)
        except Exception as exc:  # reported whole by describe(), not as a dead actor
            self.error = describe(exc)

    def describe(self) -> dict:
        """What this worker runs, or why it cannot (``error``: the encoder did not load)."""
        if self.fuser is None:
            return {"error": self.error, "pid": os.getpid()}
        enc = self.fuser.encoder
        return {"encoder": enc.name, "dim": enc.dim, "device": str(self.device), "pid": os.getpid()}

    def fuse(
        self, capture: str, capture_options: CaptureOptions, fusion: FusionConfig, shard: Shard
    ) -> tuple[ShardReport, Partial | None]:
        return self.fuser.fuse(capture, capture_options, fusion, shard)

    def merge(self, a: Partial, b: Partial) -> tuple[ShardReport, Partial]:
        return self.fuser.merge(a, b)


@dataclass
class _Pool:
    key: tuple
    actors: list
    info: dict
    load: list[int] = field(default_factory=list)

    def least_busy(self) -> int:
        return min(range(len(self.actors)), key=self.load.__getitem__)


class RayBackend:
    """Fuse captures on a Ray cluster.

    Args:
        address: an existing cluster (``ray://host:10001``, ``host:6379`` or ``auto``); None
            starts a local cluster on this machine, stopped again by :meth:`close`.
        workers: encoder actors (default: one per GPU when the cluster has GPUs and the
            device is not ``cpu``, else one per ``cpus_per_worker`` CPUs).
        cpus_per_worker: CPUs each actor reserves (and the torch / numba threads it uses).
        gpus_per_worker: GPUs each actor reserves (default 1 with GPUs in the cluster and a
            device other than ``cpu``, else 0).
        shard_frames: frames per shard; larger shards move fewer bytes per frame (partials
            of consecutive frames overlap), smaller ones balance load better.
        max_inflight: tasks (shards and merges) in flight at once (default 2 per worker).
        init_options: extra keyword arguments for ``ray.init`` (``object_store_memory``,
            ``runtime_env``, ...).
        start_timeout_s: how long workers may take to start and load the encoder (they
            wait for free CPUs / GPUs in the cluster) before the run fails with the reason.
    """

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        *,
        workers: int | None = None,
        cpus_per_worker: float = 1.0,
        gpus_per_worker: float | None = None,
        shard_frames: int = DEFAULT_SHARD_FRAMES,
        max_inflight: int | None = None,
        init_options: dict | None = None,
        start_timeout_s: float = 300.0,
    ) -> None:
        if workers is not None and workers < 1:
            raise ConfigError(f"workers must be >= 1, got {workers}")
        if not cpus_per_worker > 0:
            raise ConfigError(f"cpus_per_worker must be > 0, got {cpus_per_worker}")
        if gpus_per_worker is not None and gpus_per_worker < 0:
            raise ConfigError(f"gpus_per_worker must be >= 0, got {gpus_per_worker}")
        if shard_frames < 1:
            raise ConfigError(f"shard_frames must be >= 1, got {shard_frames}")
        if max_inflight is not None and max_inflight < 2:
            raise ConfigError(f"max_inflight must be >= 2, got {max_inflight}")
        self.ray = import_ray()
        self.address = address
        self.workers = workers
        self.cpus_per_worker = cpus_per_worker
        self.gpus_per_worker = gpus_per_worker
        self.shard_frames = shard_frames
        self.max_inflight = max_inflight
        self.start_timeout_s = start_timeout_s
        self._started_cluster = False
        self._pool: _Pool | None = None
        self._lock = threading.Lock()
        if not self.ray.is_initialized():
            kwargs = {"include_dashboard": False, "log_to_driver": False} | (init_options or {})
            try:
                if address is None:
                    self.ray.init(**kwargs)
                    self._started_cluster = True
                else:
                    check_reachable(address)
                    self.ray.init(address=address, **kwargs)
            except ConnectionError as exc:
                raise InsituError(f"cannot reach the Ray cluster at {address}: {exc}") from None

    # --------------------------------------------------------------------------- workers
    def cluster(self) -> dict:
        """The cluster's total resources (CPU, GPU, memory, ...)."""
        return dict(self.ray.cluster_resources())

    def _plan_workers(self, device: str | None) -> tuple[int, float]:
        res = self.cluster()
        gpus = res.get("GPU", 0.0) if device != "cpu" else 0.0
        per_gpu = (
            self.gpus_per_worker if self.gpus_per_worker is not None else (1.0 if gpus else 0.0)
        )
        if device is not None and device.startswith("cuda") and not gpus:
            raise ConfigError(f"device {device!r} asked for, but the Ray cluster has no GPUs")
        if self.workers is not None:
            n = self.workers
        elif per_gpu:
            n = max(1, int(gpus // per_gpu))
        else:
            n = max(1, int(res.get("CPU", 1.0) // self.cpus_per_worker))
        return n, per_gpu

    def _workers_for(self, options, vocabulary: Vocabulary) -> _Pool:
        device = None if options.device in (None, "auto") else options.device
        key = (options.encoder, device, options.cache_dir, vocabulary.names, vocabulary.stuff)
        if self._pool is not None and self._pool.key == key:
            return self._pool
        self.release_workers()
        n, per_gpu = self._plan_workers(device)
        actor_cls = self.ray.remote(FuseWorker)
        threads = max(1, int(self.cpus_per_worker))
        # A worker lost to a node failure is restarted and its task retried; errors in the
        # data come back as values (ShardReport.error) and are never retried.
        actors = [
            actor_cls.options(
                num_cpus=self.cpus_per_worker,
                num_gpus=per_gpu,
                max_restarts=1,
                max_task_retries=1,
            ).remote(
                options.encoder,
                vocabulary,
                # On a GPU worker, the device is the GPU Ray assigned to it.
                device="cpu" if device == "cpu" else None,
                cache_dir=options.cache_dir,
                threads=threads,
            )
            for _ in range(n)
        ]
        try:
            infos = self.ray.get(
                [a.describe.remote() for a in actors], timeout=self.start_timeout_s
            )
        except self.ray.exceptions.GetTimeoutError:
            for a in actors:
                self.ray.kill(a)
            free = self.ray.available_resources()
            raise InsituError(
                f"{n} Ray workers ({self.cpus_per_worker:g} CPU, {per_gpu:g} GPU each) did not "
                f"start within {self.start_timeout_s:g} s; the cluster has "
                f"{free.get('CPU', 0):g} CPUs and {free.get('GPU', 0):g} GPUs free "
                "(ask for fewer --workers, or wait for other jobs)"
            ) from None
        except self.ray.exceptions.RayError as exc:
            for a in actors:
                self.ray.kill(a)
            raise InsituError(
                f"Ray workers could not load encoder {options.encoder!r}: {_cause(exc)}"
            ) from None
        failed = next((i["error"] for i in infos if i.get("error")), None)
        if failed is not None:
            for a in actors:
                self.ray.kill(a)
            raise InsituError(f"Ray workers could not load encoder {options.encoder!r}: {failed}")
        info = infos[0] | {"devices": sorted({i["device"] for i in infos})}
        log.info("ray: %d workers with %s on %s", n, info["encoder"], ", ".join(info["devices"]))
        self._pool = _Pool(key, actors, info, [0] * n)
        return self._pool

    def release_workers(self) -> None:
        """Stop the encoder actors (the next capture starts new ones)."""
        if self._pool is not None:
            for a in self._pool.actors:
                self.ray.kill(a)
            self._pool = None

    def close(self) -> None:
        """Stop the workers, and the local cluster if this backend started it."""
        self.release_workers()
        if self._started_cluster and self.ray.is_initialized():
            self.ray.shutdown()
            self._started_cluster = False

    def __enter__(self) -> RayBackend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------------------- fusion
    def fuse(
        self,
        capture: str | Path,
        options,
        vocabulary: Vocabulary,
        *,
        encoder=None,
        progress: bool = True,
        on_progress: ProgressFn | None = None,
    ) -> FusedCapture:
        """Fuse ``capture`` on the cluster; raises :class:`ShardError` naming the failed frame.

        One capture at a time (callers on several threads, such as the server's jobs, queue
        here): each capture already spreads over every worker.
        """
        with self._lock:
            return self._fuse(capture, options, vocabulary, encoder, progress, on_progress)

    def _fuse(self, capture, options, vocabulary, encoder, progress, on_progress) -> FusedCapture:
        ray = self.ray
        if encoder is not None:
            raise ConfigError(
                "the ray backend loads the encoder in each worker from its spec "
                "(ProcessOptions.encoder); it cannot take a built encoder"
            )
        capture = str(Path(capture).resolve())
        reader = open_capture(capture, options.capture)  # validates it before any work is sent
        shards = plan_shards(len(reader), self.shard_frames)
        pool = self._workers_for(options, vocabulary)
        inflight_cap = self.max_inflight or 2 * len(pool.actors)
        t0 = time.perf_counter()

        queue = deque(shards)
        inflight: dict = {}  # report ref -> (partial ref, actor index)
        ready: list = []  # partial refs waiting for a partner
        timings = Timings()
        skipped = 0
        moved = merged = 0
        bar = tqdm(total=len(reader), desc="encode+fuse (ray)", unit="frame", disable=not progress)

        def submit(method: str, *args) -> None:
            i = pool.least_busy()
            report_ref, partial_ref = (
                getattr(pool.actors[i], method).options(num_returns=2).remote(*args)
            )
            inflight[report_ref] = (partial_ref, i)
            pool.load[i] += 1

        try:
            while queue or inflight:
                while queue and len(inflight) < inflight_cap:
                    submit("fuse", capture, options.capture, options.fusion, queue.popleft())
                (done,), _ = ray.wait(list(inflight), num_returns=1)
                partial_ref, i = inflight.pop(done)
                pool.load[i] -= 1
                try:
                    report: ShardReport = ray.get(done)
                except ray.exceptions.RayError as exc:
                    raise ShardError(f"{capture}: a Ray worker failed: {_cause(exc)}") from None
                if report.error is not None:
                    raise ShardError(report.error)
                if report.shard is not None:
                    timings.frames += report.frames
                    timings.encode_s += report.encode_s
                    timings.fuse_s += report.fuse_s
                    skipped += sum(len(v) for v in report.skipped.values())
                    moved += report.nbytes
                    bar.update(report.shard.n_frames)
                    if on_progress is not None:
                        on_progress(0.9 * bar.n / max(1, len(reader)), "fuse")
                else:
                    merged += report.nbytes
                ready.append(partial_ref)
                while len(ready) >= 2:
                    submit("merge", ready.pop(), ready.pop())
        except BaseException:
            for ref in inflight:
                try:
                    ray.cancel(ref)
                except Exception:  # cancelling is best effort; the tasks' results are dropped
                    pass
            raise
        finally:
            bar.close()
            pool.load = [0] * len(pool.actors)  # cancelled leftovers are not waited for

        # Every shard returns a partial (an empty one when all its frames were skipped), and
        # a reader always selects at least one frame: exactly one partial is left.
        (last,) = ready
        volume = Volume.from_arrays(*ray.get(last), device=options.device)
        wall = time.perf_counter() - t0
        timings.extra |= {
            "backend": self.name,
            "workers": len(pool.actors),
            "devices": pool.info["devices"],
            "shards": len(shards),
            "shard_frames": self.shard_frames,
            "fuse_wall_s": round(wall, 3),
            "bytes_moved": moved + merged,
            "bytes_per_frame": round((moved + merged) / max(1, timings.frames)),
        }
        if skipped:
            log.warning("%s: skipped %d frames", capture, skipped)
        return FusedCapture(
            volume=volume,
            timings=timings,
            encoder_name=pool.info["encoder"],
            feature_dim=pool.info["dim"],
            format_name=reader.format_name,
            frames_skipped=skipped,
        )


def _cause(exc: Exception) -> str:
    """The useful line of a Ray error (the remote exception, not Ray's wrapping)."""
    cause = getattr(exc, "cause", None)
    if cause is not None:
        return f"{type(cause).__name__}: {cause}"
    return str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
