"""Many captures into many spaces from one YAML file (``insitu batch FILE.yaml``).

The file names the backend once and lists the captures; each entry may override the
defaults. A capture that fails is reported and the batch goes on with the next one.

Example::

    backend: ray          # local (default) or ray
    address: auto         # a running Ray cluster; leave out to start a local one
    workers: 4            # encoder actors (default: one per GPU, else per CPU)
    shard_frames: 32
    defaults:             # apply to every capture below
      encoder: bridge:lite0
      voxel: 0.04
      stride: 2
    captures:
      - capture: scans/kitchen     # relative to this file's folder
        space: kitchen
      - capture: scans/office
        space: office
        max_frames: 300
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from tqdm import tqdm

from insitu.capture import CaptureOptions
from insitu.defaults import DEFAULT_ENCODER
from insitu.errors import ConfigError, InsituError, describe
from insitu.fusion import FusionConfig
from insitu.models.cache import default_cache_dir
from insitu.spaces import ProcessOptions, process_capture
from insitu.store import Store

log = logging.getLogger(__name__)


class _Options(BaseModel):
    """What a capture entry and ``defaults`` may set (command-line flag names)."""

    model_config = ConfigDict(extra="forbid")

    encoder: str | None = None
    vocabulary: str | None = None
    cache: str | None = None
    no_cache: bool | None = None
    device: str | None = None
    weights: Literal["uniform", "quality"] | None = None
    voxel: float | None = Field(None, gt=0)
    trunc: float | None = Field(None, gt=0)
    max_depth: float | None = Field(None, gt=0)
    stride: int | None = Field(None, ge=1)
    max_frames: int | None = Field(None, ge=1)
    min_confidence: int | None = Field(None, ge=0)
    color_scale: float | None = Field(None, gt=0)
    intrinsics: tuple[float, float, float, float] | None = None
    color_intrinsics: tuple[float, float, float, float] | None = None
    keep_volume: bool | None = None


class _Entry(_Options):
    capture: str
    space: str = Field(min_length=1)


class _BatchFile(BaseModel):
    model_config = ConfigDict(extra="forbid")

    backend: Literal["local", "ray"] = "local"
    address: str | None = None
    workers: int | None = Field(None, ge=1)
    shard_frames: int | None = Field(None, ge=1)
    data: str | None = None
    defaults: _Options = Field(default_factory=_Options)
    captures: list[_Entry] = Field(min_length=1)


@dataclass(frozen=True)
class BatchJob:
    space: str
    capture: Path
    options: ProcessOptions


@dataclass(frozen=True)
class BatchSpec:
    """A parsed batch file: where to run, where to store, what to process."""

    path: Path
    backend: str
    address: str | None
    workers: int | None
    shard_frames: int | None
    data: Path | None
    jobs: tuple[BatchJob, ...]

    def backend_options(self) -> dict:
        out = {}
        if self.workers is not None:
            out["workers"] = self.workers
        if self.shard_frames is not None:
            out["shard_frames"] = self.shard_frames
        return out


@dataclass
class BatchResult:
    space: str
    capture: str
    ok: bool
    seconds: float
    version: str | None = None
    frames: int = 0
    objects: int = 0
    error: str | None = None

    def to_dict(self) -> dict:
        return self.__dict__.copy()


def _options(o: _Options, base: Path) -> ProcessOptions:
    def rel(p: str | None) -> str | None:
        return None if p is None else str((base / Path(p).expanduser()).resolve())

    capture = CaptureOptions(
        stride=o.stride or 1,
        max_frames=o.max_frames,
        max_depth_m=o.max_depth,
        min_confidence=1 if o.min_confidence is None else o.min_confidence,
        color_scale=o.color_scale or 1.0,
        intrinsics=o.intrinsics,
        color_intrinsics=o.color_intrinsics,
    )
    fusion = FusionConfig(
        voxel_size_m=o.voxel or FusionConfig.voxel_size_m,
        trunc_voxels=o.trunc or FusionConfig.trunc_voxels,
        depth_max_m=o.max_depth,
        weight_mode=o.weights or "uniform",
    )
    return ProcessOptions(
        encoder=o.encoder or DEFAULT_ENCODER,
        capture=capture,
        fusion=fusion,
        vocabulary_file=rel(o.vocabulary),
        device=o.device,
        cache_dir=None if o.no_cache else (rel(o.cache) or str(default_cache_dir())),
        keep_volume=bool(o.keep_volume),
    )


def _where(loc: tuple) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def load_batch(path: str | Path) -> BatchSpec:
    """Read and check a batch file; errors name the file, the entry and the field."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping with a 'captures' list at the top level")
    try:
        spec = _BatchFile.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(f"{_where(e['loc'])}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"{path}: {problems}") from None
    base = path.resolve().parent
    jobs = []
    for i, entry in enumerate(spec.captures):
        merged = spec.defaults.model_dump(exclude_none=True) | entry.model_dump(
            exclude_none=True, exclude={"capture", "space"}
        )
        try:
            opts = _options(_Options(**merged), base)
        except ConfigError as exc:
            raise ConfigError(f"{path}: captures[{i}] ({entry.space}): {exc}") from None
        jobs.append(
            BatchJob(entry.space, (base / Path(entry.capture).expanduser()).resolve(), opts)
        )
    return BatchSpec(
        path=path,
        backend=spec.backend,
        address=spec.address,
        workers=spec.workers,
        shard_frames=spec.shard_frames,
        data=None if spec.data is None else (base / Path(spec.data).expanduser()).resolve(),
        jobs=tuple(jobs),
    )


def run_batch(
    store: Store, jobs: tuple[BatchJob, ...] | list[BatchJob], backend, *, progress: bool = True
) -> list[BatchResult]:
    """Process every job in turn on ``backend``; one job's failure does not stop the rest."""
    results: list[BatchResult] = []
    bar = tqdm(jobs, desc="batch", unit="capture", disable=not progress, position=0)
    for job in bar:
        bar.set_postfix_str(job.space)
        t0 = time.perf_counter()
        try:
            v = process_capture(
                store, job.space, job.capture, job.options, backend=backend, progress=progress
            )
        except Exception as exc:  # one capture's failure, expected or not, ends only it
            if not isinstance(exc, InsituError):
                log.debug("%s failed", job.space, exc_info=True)
            error = describe(exc)
            log.error("%s: %s", job.space, error)
            results.append(
                BatchResult(
                    job.space, str(job.capture), False, time.perf_counter() - t0, error=error
                )
            )
            continue
        m = v.manifest
        results.append(
            BatchResult(
                job.space,
                str(job.capture),
                True,
                time.perf_counter() - t0,
                version=v.name,
                frames=m["capture"]["frames_used"],
                objects=m["counts"]["objects"],
            )
        )
    bar.close()
    return results


def summary_table(results: list[BatchResult]) -> str:
    """The batch's outcome, one row per capture, for the terminal."""
    rows = [("space", "version", "frames", "objects", "time", "result")]
    for r in results:
        rows.append(
            (
                r.space,
                r.version or "-",
                str(r.frames) if r.ok else "-",
                str(r.objects) if r.ok else "-",
                f"{r.seconds:.1f} s",
                "ok" if r.ok else f"FAILED: {r.error}",
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(5)]
    lines = [
        "  ".join(c.ljust(w) for c, w in zip(row[:5], widths, strict=True)) + "  " + row[5]
        for row in rows
    ]
    n_ok = sum(r.ok for r in results)
    lines.append(
        f"{n_ok} of {len(results)} captures processed"
        + ("" if n_ok == len(results) else f", {len(results) - n_ok} failed")
    )
    return "\n".join(lines)


__all__ = ["BatchJob", "BatchResult", "BatchSpec", "load_batch", "run_batch", "summary_table"]
