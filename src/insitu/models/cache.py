"""On-disk cache of per-frame feature maps, keyed by (encoder, frame content hash).

Re-processing a capture (another voxel size, another fusion setting) then costs no
re-encoding. The encoder part of the key (:func:`encoder_key`) is everything that changes the
maps: the encoder's options, its weight files (path, size, modification time) and the insitu
version that computed them; the frame part is the image's shape and pixels, so anything that
changes the image (``--color-scale``, another capture) changes the key. Layout::

    ROOT/<encoder slug>/encoder.json         what produced these maps (cache key, dim)
    ROOT/<encoder slug>/<ab>/<hash>.npz      features fp16 (h, w, D), x (w,), y (h,), image_hw
    ROOT/<encoder slug>/texts/<hash>.npy     one text's embedding, fp32 (D,) (TextMemo)

Files are plain ``.npz`` (loaded with ``allow_pickle=False``) written to a temporary name and
renamed into place, so an interrupted run never leaves a truncated entry behind.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import os
import re
import threading
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from insitu import __version__
from insitu.models.base import Encoder, FeatureMap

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
    from insitu.models.tiling import check_rgb  # (tiling's torch stays out of a search)

    rgb = check_rgb(rgb)
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{rgb.shape}".encode())
    h.update(memoryview(rgb).cast("B"))
    return h.hexdigest()


def weights_fingerprint(paths: Iterable[str | Path]) -> str:
    """Short hash of weight files by (resolved path, size, modification time): a replaced or
    re-downloaded file changes it without reading gigabytes on every start."""
    h = hashlib.blake2b(digest_size=8)
    for p in paths:
        p = Path(p).expanduser().resolve()
        st = p.stat()
        h.update(f"{p}|{st.st_size}|{st.st_mtime_ns};".encode())
    return h.hexdigest()


def encoder_key(encoder: Encoder) -> str:
    """What identifies an encoder's image features: its ``cache_key`` (name plus every option
    that changes them, e.g. tiled vs dense) or else its ``name``; the fingerprint of its
    ``weights_files`` when it names them; and the insitu version (the code computing them)."""
    key = str(getattr(encoder, "cache_key", encoder.name))
    files = tuple(getattr(encoder, "weights_files", ()))
    if files:
        key += f"|weights={weights_fingerprint(files)}"
    return f"{key}|insitu={__version__}"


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
        import torch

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


@functools.cache
def _npy_header(dim: int) -> bytes:
    """The header ``np.save`` writes before a (dim,) float32 array."""
    buf = io.BytesIO()
    np.save(buf, np.zeros(dim, np.float32))
    return buf.getvalue()[: -4 * dim]


class TextMemo:
    """An encoder whose text embeddings are remembered (the scene's class-name negatives,
    repeated queries), at most ``max_texts`` of them in memory, least recently used dropped
    first, and on disk under ``root`` when given (the feature cache's folder for this encoder,
    ``texts/<hash>.npy``), so a new process embeds only texts never seen before; everything
    else passes through to the wrapped encoder. Embeddings come back as (N, D) float32 numpy
    arrays whatever the encoder returns (a search then needs no torch).
    """

    def __init__(
        self, encoder: Encoder, *, max_texts: int = 4096, root: str | Path | None = None
    ) -> None:
        self.encoder = encoder
        self.name = encoder.name
        self.dim = encoder.dim
        self.max_texts = max_texts
        self.folder = (
            None
            if root is None
            else Path(root).expanduser() / _slug(encoder_key(encoder)) / "texts"
        )
        self._texts: OrderedDict[str, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def _path(self, text: str) -> Path:
        return self.folder / f"{hashlib.blake2b(text.encode(), digest_size=16).hexdigest()}.npy"

    def _read(self, texts: list[str]) -> dict[str, np.ndarray]:
        out = {}
        if self.folder is None:
            return out
        header = _npy_header(self.dim)
        for t in texts:
            try:
                data = self._path(t).read_bytes()
            except OSError:  # absent or unreadable: embed it again
                continue
            if len(data) == len(header) + 4 * self.dim and data.startswith(header):
                # The file as :meth:`_write` saves it: its values follow the fixed header
                # (np.load parsed each header: 133 negatives took 53 ms of a first search).
                out[t] = np.frombuffer(data, "<f4", offset=len(header)).astype(np.float32)
                continue
            try:
                v = np.load(io.BytesIO(data), allow_pickle=False)
            except ValueError:  # not an array: embed it again
                continue
            if v.shape == (self.dim,) and v.dtype == np.float32:
                out[t] = v
        return out

    def _write(self, fresh: dict[str, np.ndarray]) -> None:
        if self.folder is None or not fresh:
            return
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            for t, v in fresh.items():
                path = self._path(t)
                tmp = path.with_name(f".{path.stem}.{os.getpid()}.{threading.get_ident()}.tmp.npy")
                np.save(tmp, v)
                os.replace(tmp, path)
        except OSError:  # a read-only or full cache only costs the next process the embedding
            pass

    def __getattr__(self, item: str):
        if item == "encoder":  # not set yet (copy, unpickling): no recursion
            raise AttributeError(item)
        return getattr(self.encoder, item)

    def encode_text(self, texts: list[str]) -> np.ndarray:
        if not texts:
            return np.zeros((0, self.dim), dtype=np.float32)
        unique = list(dict.fromkeys(texts))
        with self._lock:
            known = {t: self._texts[t] for t in unique if t in self._texts}
        # The model runs outside the lock: other threads' remembered texts stay served.
        missing = [t for t in unique if t not in known]
        known |= self._read(missing)
        missing = [t for t in missing if t not in known]
        if missing:
            emb = np.asarray(self.encoder.encode_text(missing), dtype=np.float32)
            fresh = dict(zip(missing, emb, strict=True))
            self._write(fresh)
            known |= fresh
        with self._lock:
            for t in unique:
                self._texts[t] = known[t]
                self._texts.move_to_end(t)
            while len(self._texts) > self.max_texts:
                self._texts.popitem(last=False)
        return np.stack([known[t] for t in texts])


class CachedEncoder:
    """An encoder whose ``encode_image_dense`` reads from / writes to a :class:`FeatureCache`.

    Maps come back as fp16-rounded float32 (what fusion stores anyway), the same on a miss
    as on a hit; text embeddings are remembered in memory and beside the maps
    (:class:`TextMemo`), so a process whose frames and class names were all seen before
    runs no model at all.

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
        self._texts = TextMemo(encoder, root=self.cache.root)

    @property
    def cache_key(self) -> str:
        return self.cache.key

    def __getattr__(self, item: str):
        # Expose the wrapped encoder's extras (zero_shot_temperature, config, ...).
        if item == "encoder":
            raise AttributeError(item)
        return getattr(self.encoder, item)

    def encode_text(self, texts: list[str]) -> np.ndarray:
        return self._texts.encode_text(texts)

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
