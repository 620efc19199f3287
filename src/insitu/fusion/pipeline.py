"""The fusion loop: frames (and, optionally, each frame's feature maps) into a volume, timed.

Every front end fuses through :func:`fuse_frames`: ``insitu fuse`` (geometry and colour), and
:func:`insitu.pipeline.fuse_semantic` (features and class probabilities from an encoder), locally
or per Ray shard.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from tqdm import tqdm

from insitu.capture.frame import Frame
from insitu.capture.prefetch import PREFETCH_FRAMES, prefetched
from insitu.fusion.config import COLOR, ChannelSpec, FusionConfig
from insitu.fusion.volume import Volume
from insitu.models.base import FeatureMap

MapsFn = Callable[[Frame], dict[str, FeatureMap]]
"""A frame's maps for the volume's channels other than colour (e.g. encoder features)."""


@dataclass
class Timings:
    encode_s: float = 0.0
    """Time spent computing the frames' maps (the encoder and segmenter)."""
    fuse_s: float = 0.0
    scene_s: float = 0.0
    frames: int = 0
    extra: dict = field(default_factory=dict)
    """Backend facts (workers, shards, bytes moved), merged into :meth:`to_dict`."""

    @property
    def fuse_ms_per_frame(self) -> float:
        return 1000 * self.fuse_s / max(1, self.frames)

    def to_dict(self) -> dict:
        return {
            "encode_s": round(self.encode_s, 3),
            "fuse_s": round(self.fuse_s, 3),
            "scene_s": round(self.scene_s, 3),
            "frames": self.frames,
            "fuse_ms_per_frame": round(self.fuse_ms_per_frame, 2),
            "encode_ms_per_frame": round(1000 * self.encode_s / max(1, self.frames), 2),
        } | self.extra


def fuse_frames(
    frames: Iterable[Frame],
    config: FusionConfig | None = None,
    *,
    volume: Volume | None = None,
    channels: tuple[ChannelSpec, ...] = (COLOR,),
    device=None,
    maps: MapsFn | None = None,
    total: int | None = None,
    progress: bool = True,
    on_frame: Callable[[int, Frame], None] | None = None,
    timings: Timings | None = None,
    desc: str = "fuse",
    prefetch: int = PREFETCH_FRAMES,
) -> tuple[Volume, Timings]:
    """Integrate ``frames`` into ``volume`` (a new one from ``config`` and ``channels`` when
    None), with ``maps(frame)`` for its other channels when given. The next ``prefetch``
    frames are read and decoded on a thread of their own meanwhile
    (:func:`~insitu.capture.prefetch.prefetched`; 0: in line).

    ``on_frame(i, frame)`` is called after each frame (for job progress reporting). Returns
    the volume and ``timings`` (a new one when None) with this run's times added.
    """
    vol = volume if volume is not None else Volume(config, channels=channels, device=device)
    t = timings or Timings()
    bar = tqdm(
        prefetched(frames, prefetch), total=total, desc=desc, unit="frame", disable=not progress
    )
    for i, frame in enumerate(bar):
        t0 = time.perf_counter()
        frame_maps = maps(frame) if maps is not None else None
        t1 = time.perf_counter()
        vol.integrate(frame, maps=frame_maps)
        t.encode_s += t1 - t0
        t.fuse_s += time.perf_counter() - t1
        t.frames += 1
        if on_frame is not None:
            on_frame(i, frame)
        if t.frames % 10 == 0:
            bar.set_postfix(blocks=vol.n_blocks, refresh=False)
    bar.close()
    return vol, t
