"""Shards: contiguous runs of a capture's frames, fused independently into partial volumes.

A partial volume travels as ``(header, arrays)`` (:meth:`insitu.fusion.Volume.to_arrays`):
plain numpy arrays of (weighted sum, weight) pairs and a JSON-able header, which Ray's object
store holds without copies. Partials reduce by addition
(:meth:`~insitu.fusion.Volume.merge_arrays_`).

Contiguous shards (rather than every N-th frame) keep each partial small: consecutive frames
see the same part of the room, so a shard's partial covers one region, not the whole space.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from insitu.capture import CaptureOptions, open_capture
from insitu.capture.base import CaptureReader, SkipLog
from insitu.errors import ConfigError
from insitu.fusion import FusionConfig, Volume
from insitu.models.base import Encoder
from insitu.models.segment import ZeroShotSegmenter
from insitu.models.vocabulary import Vocabulary
from insitu.pipeline import Timings, fuse_semantic, semantic_volume

Partial = tuple[dict, dict[str, np.ndarray]]
"""A partial volume as ``(header, arrays)``."""


@dataclass(frozen=True)
class Shard:
    """Selected frames ``start .. stop - 1`` of a capture (positions after stride)."""

    index: int
    start: int
    stop: int

    @property
    def n_frames(self) -> int:
        return self.stop - self.start


def plan_shards(n_frames: int, shard_frames: int) -> list[Shard]:
    """Split ``n_frames`` selected frames into contiguous shards of ``shard_frames``."""
    if shard_frames < 1:
        raise ConfigError(f"shard_frames must be >= 1, got {shard_frames}")
    return [
        Shard(i, start, min(n_frames, start + shard_frames))
        for i, start in enumerate(range(0, n_frames, shard_frames))
    ]


@dataclass
class ShardReport:
    """What fusing (or merging) produced, small enough to send to the driver."""

    shard: Shard | None
    """None for a merge of two partials."""
    frames: int = 0
    skipped: dict[str, list[int]] = field(default_factory=dict)
    encode_s: float = 0.0
    fuse_s: float = 0.0
    nbytes: int = 0
    """Size of the partial volume produced (what moves between workers)."""
    error: str | None = None
    """Set when the shard failed: the frame and the cause."""


def partial_nbytes(partial: Partial) -> int:
    return sum(a.nbytes for a in partial[1].values())


class ShardFuser:
    """Fuses shards of captures with one encoder and segmenter, built once and reused.

    Each Ray worker holds one; it needs nothing from the process that made it.

    Args:
        encoder: the image encoder (loaded by the caller: once per worker).
        vocabulary: classes of the zero-shot segmenter.
        device: where volumes live (None: CUDA when present).
    """

    def __init__(self, encoder: Encoder, vocabulary: Vocabulary, *, device=None) -> None:
        self.encoder = encoder
        self.segmenter = ZeroShotSegmenter(encoder, vocabulary)
        self.device = device
        self._reader: tuple[tuple, CaptureReader] | None = None

    def reader(self, capture: str | Path, options: CaptureOptions) -> CaptureReader:
        """The capture's reader, kept between shards of the same capture."""
        key = (str(capture), options)
        if self._reader is None or self._reader[0] != key:
            self._reader = (key, open_capture(capture, options))
        return self._reader[1]

    def fuse(
        self,
        capture: str | Path,
        capture_options: CaptureOptions,
        fusion: FusionConfig,
        shard: Shard,
    ) -> tuple[ShardReport, Partial | None]:
        """Fuse one shard into a new partial volume.

        A failure does not raise: it comes back in ``report.error``, naming the capture, the
        frame and the cause, with no partial (so a driver can tell a bad frame from a lost
        worker, and report it without unwrapping remote tracebacks).
        """
        report = ShardReport(shard)
        current = shard.start
        try:
            reader = self.reader(capture, capture_options)
            if shard.stop > len(reader):
                raise ConfigError(
                    f"shard {shard.index} asks for frames up to {shard.stop - 1}, "
                    f"the capture has {len(reader)} selected frames"
                )
            reader.skipped = SkipLog()

            def frames():
                nonlocal current
                for k in range(shard.start, shard.stop):
                    current = k
                    frame = reader.frame(k)
                    if frame is not None:
                        yield frame

            volume = semantic_volume(fusion, self.encoder, self.segmenter, device=self.device)
            timings = fuse_semantic(
                frames(), volume, self.encoder, self.segmenter, progress=False, timings=Timings()
            )
            partial = volume.to_arrays()
        except Exception as exc:  # reported to the driver with the frame that failed
            where = f"frame {current}"
            try:
                where += f" (source frame {self._reader[1].source_index(current)})"
            except Exception:
                pass
            report.error = f"{capture}: shard {shard.index}, {where}: {type(exc).__name__}: {exc}"
            return report, None
        report.frames = timings.frames
        report.skipped = reader.skipped.reasons
        report.encode_s, report.fuse_s = timings.encode_s, timings.fuse_s
        report.nbytes = partial_nbytes(partial)
        return report, partial

    def merge(self, a: Partial, b: Partial) -> tuple[ShardReport, Partial]:
        """The partial of both (sums and weights added voxel by voxel), and its size."""
        out = Volume.from_arrays(*a).merge_arrays_(*b).to_arrays()
        return ShardReport(None, nbytes=partial_nbytes(out)), out
