"""Fusion in this process: every frame in order into one volume."""

from __future__ import annotations

from pathlib import Path

from insitu.capture import open_capture
from insitu.execution.base import FusedCapture
from insitu.models.registry import load_encoder
from insitu.models.segment import ZeroShotSegmenter
from insitu.models.vocabulary import Vocabulary
from insitu.pipeline import ProgressFn, fuse_semantic, semantic_volume


class LocalBackend:
    """The default backend: this process, its CPU threads or its GPU."""

    name = "local"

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
        reader = open_capture(capture, options.capture)
        if encoder is None:
            encoder = load_encoder(
                options.encoder, device=options.device, cache_dir=options.cache_dir
            )
        cache = getattr(encoder, "cache", None)  # a CachedEncoder's FeatureCache
        hits, misses = (cache.stats.hits, cache.stats.misses) if cache is not None else (0, 0)
        segmenter = ZeroShotSegmenter(encoder, vocabulary)
        volume = semantic_volume(options.fusion, encoder, segmenter, device=options.device)
        timings = fuse_semantic(
            reader,
            volume,
            encoder,
            segmenter,
            total=len(reader),
            progress=progress,
            on_progress=on_progress,
        )
        timings.extra["backend"] = self.name
        if cache is not None:  # how many of this capture's maps were read back
            timings.extra["feature_cache"] = {
                "folder": str(cache.folder),
                "hits": cache.stats.hits - hits,
                "misses": cache.stats.misses - misses,
            }
        return FusedCapture(
            volume=volume,
            timings=timings,
            encoder_name=encoder.name,
            feature_dim=encoder.dim,
            format_name=reader.format_name,
            frames_skipped=reader.skipped.count,
        )

    def close(self) -> None:
        pass

    def __enter__(self) -> LocalBackend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
