"""What the routes share (the store, the job runner, the scene cache, per-space write locks)
and the ``Annotated`` dependencies that hand it to them."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, Request

from insitu.capture import CaptureOptions
from insitu.fusion import FusionConfig
from insitu.pipeline import ProcessOptions
from insitu.server.archive import ArchiveLimits
from insitu.server.jobs import JobRunner
from insitu.server.scenes import EncoderFactory, SceneCache
from insitu.server.settings import ServerSettings
from insitu.server.uploads import CaptureLimits
from insitu.spaces.learning import DiffCache, ModelCache
from insitu.store import Store, Version


class SpaceLocks:
    """One lock per space (by lower-case name): writes to one space are serialised within
    this server, reads take no lock. (The store adds its own file locks across processes.)"""

    def __init__(self) -> None:
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()

    @contextmanager
    def write(self, space: str) -> Iterator[None]:
        with self._guard:
            lock = self._locks.setdefault(space.lower(), threading.Lock())
        with lock:
            yield


@dataclass
class ServerContext:
    settings: ServerSettings
    store: Store
    token: str
    jobs: JobRunner
    scenes: SceneCache
    encoder_for: EncoderFactory
    locks: SpaceLocks = field(default_factory=SpaceLocks)
    models: ModelCache = field(default_factory=ModelCache)
    """Loaded in-situ models, by their files."""
    diffs: DiffCache = field(default_factory=DiffCache)
    """Recent diffs (the missing-objects mesh after a diff is then cheap)."""
    fuse_backend: Any = None
    """The Ray backend processing jobs fuse on (``settings.backend == "ray"``); None: local."""
    live: Any = None
    """The live-capture sessions (:class:`insitu.live.registry.LiveSessions`), made on first use."""

    @property
    def uploads(self) -> Path:
        return self.settings.server_dir / "uploads"

    @property
    def archive_limits(self) -> ArchiveLimits:
        s = self.settings
        return ArchiveLimits(s.max_extract_bytes, s.max_extract_ratio, s.max_members)

    @property
    def capture_limits(self) -> CaptureLimits:
        s = self.settings
        return CaptureLimits(s.max_image_pixels, s.max_capture_pixels, s.max_capture_frames)

    def process_options(self, *, voxel_size_m: float | None = None, **capture) -> ProcessOptions:
        s = self.settings
        return ProcessOptions(
            encoder=s.encoder,
            capture=CaptureOptions(**capture),
            fusion=FusionConfig(voxel_size_m=voxel_size_m or s.voxel_size_m),
            vocabulary_file=s.vocabulary_file,
            device=s.device,
            cache_dir=s.cache_dir,
        )

    def version(self, space: str, version: str) -> Version:
        return self.store.get_version(space, version)

    def diff(self, space: str, base: str, version: str):
        """:func:`insitu.spaces.diff_space` with this server's scene, model and diff caches."""
        from insitu.spaces.learning import diff_space

        return diff_space(
            self.store,
            space,
            base,
            version,
            device=self.settings.device,
            scene_of=self.scenes.scene,
            models=self.models,
            cache=self.diffs,
        )


def get_context(request: Request) -> ServerContext:
    return request.app.state.ctx


def get_store(request: Request) -> Store:
    return request.app.state.ctx.store


Ctx = Annotated[ServerContext, Depends(get_context)]
StoreDep = Annotated[Store, Depends(get_store)]
