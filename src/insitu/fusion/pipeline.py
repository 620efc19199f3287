"""Fusing a whole capture, with progress and a summary."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from tqdm import tqdm

from insitu.capture.frame import Frame
from insitu.fusion.config import COLOR, ChannelSpec, FusionConfig
from insitu.fusion.volume import Volume


@dataclass
class FuseStats:
    frames_used: int = 0
    frames_skipped: int = 0
    seconds: float = 0.0

    @property
    def ms_per_frame(self) -> float:
        return 1000 * self.seconds / max(1, self.frames_used)


def fuse_frames(
    frames: Iterable[Frame],
    config: FusionConfig | None = None,
    *,
    volume: Volume | None = None,
    channels: tuple[ChannelSpec, ...] = (COLOR,),
    device=None,
    total: int | None = None,
    progress: bool = True,
    on_frame: Callable[[int, Frame], None] | None = None,
) -> tuple[Volume, FuseStats]:
    """Integrate ``frames`` into ``volume`` (a new one from ``config`` when None).

    ``on_frame(i, frame)`` is called after each frame (for job progress reporting).
    """
    vol = volume or Volume(config, channels=channels, device=device)
    stats = FuseStats()
    t0 = time.perf_counter()
    bar = tqdm(frames, total=total, desc="fuse", unit="frame", disable=not progress)
    for i, frame in enumerate(bar):
        vol.integrate(frame)
        stats.frames_used += 1
        if on_frame is not None:
            on_frame(i, frame)
        if stats.frames_used % 10 == 0:
            bar.set_postfix(blocks=vol.n_blocks, refresh=False)
    bar.close()
    stats.seconds = time.perf_counter() - t0
    return vol, stats
