"""The backend interface and what a backend returns."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from insitu.errors import InsituError
from insitu.fusion import Volume
from insitu.models.vocabulary import Vocabulary
from insitu.pipeline import ProcessOptions, ProgressFn, Timings

BACKENDS = ("local", "ray")


class ShardError(InsituError):
    """A shard of a capture could not be fused; the message names the frame and the cause."""


@dataclass
class FusedCapture:
    """One capture fused into one volume, with what the run found out on the way."""

    volume: Volume
    timings: Timings
    encoder_name: str
    feature_dim: int
    format_name: str
    frames_skipped: int


class FuseBackend(Protocol):
    name: str

    def fuse(
        self,
        capture: str | Path,
        options: ProcessOptions,
        vocabulary: Vocabulary,
        *,
        encoder=None,
        progress: bool = True,
        on_progress: ProgressFn | None = None,
    ) -> FusedCapture:
        """Fuse every selected frame of ``capture`` with colour, features and classes."""
        ...

    def close(self) -> None:
        """Release workers (a no-op for the local backend)."""
        ...
