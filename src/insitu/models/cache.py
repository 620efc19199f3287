"""On-disk cache of per-frame feature maps, keyed by (encoder, frame content hash).

Re-processing a capture (another voxel size, another fusion setting) then costs no
re-encoding. Layout::

    ROOT/<encoder slug>/encoder.json         what produced these maps (name, cache key, dim)
    ROOT/<encoder slug>/<ab>/<hash>.npz      features fp16 (h, w, D), x (w,), y (h,), image_hw

Files are plain ``.npz`` (loaded with ``allow_pickle=False``) written to a temporary name and
renamed into place, so an interrupted run never leaves a truncated entry behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from insitu.models.base import Encoder, FeatureMap
from insitu.models.tiling import check_rgb

CACHE_ENV = "INSITU_CACHE"


def default_cache_dir() -> Path:
    """``$INSITU_CACHE`` if set, else the user cache dir (``~/.cache/insitu/features`` on
    Linux)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env).expanduser()
    from platformdirs import user_cache_dir

    return Path(user_cache_dir("insitu")) / "features"


def frame_hash(rgb: np.ndarray) -> str:
    """Content hash (hex) of one (H, W, 3) uint8 image: its shape and its pixels."""
    rgb = check_rgb(rgb)
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{rgb.shape}".encode())
    h.update(memoryview(rgb).cast("B"))
    return h.hexdigest()


def encoder_key(encoder: Encoder) -> str:
    """What identifies an encoder's image features: its ``cache_key`` (name plus every option
    that changes them, e.g. tiled vs dense) when it has one, else its ``name``."""
    return str(getattr(encoder, "cache_key", encoder.name))


def _slug(key: str) -> str:
    readable = re.sub(r"[^A-Za-z0-9._-]+", "_", key.split("?")[0])[:60]
    return f"{readable}-{hashlib.blake2b(key.encode(), digest_size=6).hexdigest()}"


@dataclass
class CacheStats:
    hits: int = 0
    misses: int = 0


class FeatureCache:
    """Feature maps of one encoder configuration under ``root``.

    Args:
        root: cache folder (shared by all encoders; each gets its own sub-folder).
        key: the encoder's :func:`encoder_key`.
        dim: the encoder's feature dimension (checked on every read).
    """

    def __init__(self, root: str | Path, key: str, dim: int) -> None:
        self.root = Path(root).expanduser()
        self.key = key
        self.dim = int(dim)
        self.folder = self.root / _slug(key)
        self.stats = CacheStats()

    def _path(self, digest: str) -> Path:
        return self.folder / digest[:2] / f"{digest}.npz"

    def get(self, digest: str) -> FeatureMap | None:
        path = self._path(digest)
        if not path.is_file():
            self.stats.misses += 1
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                feats, x, y, hw = z["features"], z["x"], z["y"], z["image_hw"]
            fmap = FeatureMap(
                torch.from_numpy(feats.astype(np.float32)),
                torch.from_numpy(x.astype(np.float32)),
                torch.from_numpy(y.astype(np.float32)),
                (int(hw[0]), int(hw[1])),
            )
        except (OSError, KeyError, ValueError):  # unreadable or foreign file: recompute
            self.stats.misses += 1
            return None
        if fmap.dim != self.dim:
            self.stats.misses += 1
            return None
        self.stats.hits += 1
        return fmap

    def put(self, digest: str, fmap: FeatureMap) -> Path:
        path = self._path(digest)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._write_meta()
        feats, x, y = fmap.numpy()
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(
            tmp,
            features=feats.astype(np.float16),
            x=x.astype(np.float32),
            y=y.astype(np.float32),
            image_hw=np.asarray(fmap.image_hw, dtype=np.int64),
        )
        os.replace(tmp, path)
        return path

    def _write_meta(self) -> None:
        meta = self.folder / "encoder.json"
        if not meta.exists():
            self.folder.mkdir(parents=True, exist_ok=True)
            meta.write_text(json.dumps({"cache_key": self.key, "dim": self.dim}, indent=1))

    def __len__(self) -> int:
        return sum(1 for _ in self.folder.glob("*/*.npz")) if self.folder.is_dir() else 0

    def size_bytes(self) -> int:
        if not self.folder.is_dir():
            return 0
        return sum(p.stat().st_size for p in self.folder.glob("*/*.npz"))


class CachedEncoder:
    """An encoder whose ``encode_image_dense`` reads from / writes to a :class:`FeatureCache`.

    Maps come back as fp16-rounded float32 (what fusion stores anyway), the same on a miss
    as on a hit; texts pass through (memoised in memory).

    Args:
        encoder: the encoder to wrap.
        cache_dir: cache root (default :func:`default_cache_dir`).
    """

    def __init__(self, encoder: Encoder, cache_dir: str | Path | None = None) -> None:
        self.encoder = encoder
        self.name = encoder.name
        self.dim = encoder.dim
        self.cache = FeatureCache(
            cache_dir or default_cache_dir(), encoder_key(encoder), encoder.dim
        )
        self._texts: dict[str, torch.Tensor] = {}

    @property
    def cache_key(self) -> str:
        return self.cache.key

    def __getattr__(self, item: str):
        # Expose the wrapped encoder's extras (zero_shot_temperature, config, ...).
        if item == "encoder":
            raise AttributeError(item)
        return getattr(self.encoder, item)

    def encode_text(self, texts: list[str]) -> torch.Tensor:
        missing = [t for t in dict.fromkeys(texts) if t not in self._texts]
        if missing:
            for t, v in zip(missing, self.encoder.encode_text(missing), strict=True):
                self._texts[t] = v
        if not texts:
            return torch.zeros(0, self.dim)
        return torch.stack([self._texts[t] for t in texts])

    def encode_image_dense(self, rgb: np.ndarray) -> FeatureMap:
        digest = frame_hash(rgb)
        fmap = self.cache.get(digest)
        if fmap is None:
            fmap = self.encoder.encode_image_dense(rgb)
            self.cache.put(digest, fmap)
            # Same values whether they came from the model or the cache.
            fmap = FeatureMap(fmap.features.half().float(), fmap.x, fmap.y, fmap.image_hw)
        return fmap

    def contains(self, rgb: np.ndarray) -> bool:
        return self.cache._path(frame_hash(rgb)).is_file()
