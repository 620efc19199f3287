"""TEST UTILITY ONLY: an "encoder" that reads the answer from a synthetic capture's labels.

:class:`OracleEncoder` implements the :class:`insitu.models.Encoder` protocol so that fusion,
objects, query and learning can be tested end to end with features whose truth is known. It
is not a vision model: it looks the image up by content in the capture(s) it was built from
and turns that frame's label images into features.

- Text: every class name has a fixed random unit vector, derived from a hash of the name
  (so the space is the same for every capture). Templates such as "a photo of a {}" are
  stripped first, so "chair", "a chair" and "a photo of a chair." all give the chair vector.
- Image: cells of ``cell_px`` x ``cell_px`` pixels (FeatureMap.regular); each cell takes the
  majority instance of its pixels and gets ``normalize(class vector + instance_weight *
  instance vector + noise * gaussian)``; the noise is seeded per frame, so it is repeatable.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from insitu.errors import ConfigError, NotFound, ShapeError
from insitu.models.base import FeatureMap
from insitu.synth.groundtruth import load_ground_truth
from insitu.synth.writer import rgb_digest

_TEMPLATES = re.compile(
    r"^(?:(?:a|an|the)\s+)?(?:(?:photo|picture|image|rendering|render)\s+of\s+)?"
    r"(?:(?:a|an|the|one)\s+)?"
)


def normalize_text(text: str) -> str:
    """Lower-cased class name with templates ("a photo of a {}", "a {}") and punctuation off."""
    t = re.sub(r"[^\w\s-]", " ", text.lower())
    t = " ".join(t.split())
    return _TEMPLATES.sub("", t, count=1).strip()


def _unit(key: str, dim: int) -> np.ndarray:
    seed = int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little")
    v = np.random.default_rng(seed).standard_normal(dim)
    return v / np.linalg.norm(v)


class OracleEncoder:
    """TEST UTILITY: ground-truth features for images of synthetic captures.

    Args:
        captures: one or more folders written by :func:`insitu.synth.write_capture`.
        dim: feature dimension D.
        cell_px: cell size in pixels (the map is about (H / cell_px, W / cell_px)).
        instance_weight: weight of the per-instance appearance vector.
        noise: standard deviation of the per-cell Gaussian noise before normalisation.
        seed: seed of the noise.
    """

    name = "oracle-test-only"

    def __init__(
        self,
        captures: str | Path | Sequence[str | Path],
        *,
        dim: int = 64,
        cell_px: int = 4,
        instance_weight: float = 0.3,
        noise: float = 0.05,
        seed: int = 0,
    ) -> None:
        if dim < 2 or cell_px < 1 or instance_weight < 0 or noise < 0:
            raise ConfigError("OracleEncoder: need dim >= 2, cell_px >= 1, weights >= 0")
        self.dim, self.cell_px = dim, cell_px
        self.instance_weight, self.noise, self.seed = instance_weight, noise, seed
        folders = [captures] if isinstance(captures, str | Path) else list(captures)
        self._frames: dict[str, tuple[Path, int]] = {}
        self._classes: dict[Path, dict[int, str]] = {}
        for folder in (Path(f).resolve() for f in folders):
            gt = load_ground_truth(folder)
            self._classes[folder] = {o.instance_id: o.class_name for o in gt.room.all_objects()}
            for fr in gt.raw["frames"]:
                self._frames.setdefault(fr["rgb_sha1"], (folder, int(fr["index"])))

    def encode_text(self, texts: list[str]) -> torch.Tensor:
        """(N, D) float32 unit vectors: the class vector of each (template-stripped) text."""
        if isinstance(texts, str):
            raise ShapeError("encode_text: expected a list of strings, got one string")
        out = np.stack([self.class_vector(t) for t in texts]) if texts else np.zeros((0, self.dim))
        return torch.from_numpy(out.astype(np.float32))

    def class_vector(self, text: str) -> np.ndarray:
        """(D,) float64 unit vector of a class name (templates stripped)."""
        return _unit(f"class:{normalize_text(text)}", self.dim)

    def encode_image_dense(self, rgb: np.ndarray) -> FeatureMap:
        """Features of a frame of one of the captures, found by its pixels.

        Raises:
            NotFound: the image is not (bit for bit) a frame of the captures, e.g. resized.
        """
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ShapeError(f"rgb: expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        key = rgb_digest(rgb)
        if key not in self._frames:
            raise NotFound(
                "OracleEncoder: image is not a frame of its captures (it only "
                "knows unmodified frames; was the colour resized?)"
            )
        folder, index = self._frames[key]
        return self.encode_frame(folder, index)

    def encode_frame(self, capture: str | Path, index: int) -> FeatureMap:
        """Features of frame ``index`` of ``capture``, one of the folders given (no lookup)."""
        folder = Path(capture).resolve()
        if folder not in self._classes:
            raise NotFound(f"OracleEncoder: {capture} is not one of its captures")
        instance = _read_u16(folder / f"frame-{index:06d}.instance.png")
        return self.encode_labels(instance, self._classes[folder], frame_seed=index)

    def encode_labels(
        self, instance: np.ndarray, classes: Mapping[int, str], *, frame_seed: int = 0
    ) -> FeatureMap:
        """Features from an (H, W) instance-id image; cells take their majority instance.

        Args:
            instance: (H, W) integer instance ids.
            classes: instance id -> class name (ids missing from it count as "none").
            frame_seed: varies the noise.
        """
        H, W = instance.shape
        h, w = max(1, H // self.cell_px), max(1, W // self.cell_px)
        labels, inv = np.unique(instance, return_inverse=True)
        cell = ((np.arange(H) * h) // H)[:, None] * w + ((np.arange(W) * w) // W)[None, :]
        counts = np.bincount(
            (cell.ravel() * len(labels) + inv.ravel()), minlength=h * w * len(labels)
        ).reshape(h * w, len(labels))
        major = labels[np.argmax(counts, axis=1)]
        table = {int(i): self._vector(int(i), classes) for i in np.unique(major)}
        feats = np.stack([table[int(i)] for i in major])
        rng = np.random.default_rng([self.seed, frame_seed])
        feats = feats + self.noise * rng.standard_normal(feats.shape)
        feats /= np.linalg.norm(feats, axis=1, keepdims=True)
        tensor = torch.from_numpy(feats.astype(np.float32).reshape(h, w, self.dim))
        return FeatureMap.regular(tensor, (H, W))

    def _vector(self, instance_id: int, classes: Mapping[int, str]) -> np.ndarray:
        v = self.class_vector(classes.get(instance_id, "none"))
        return v + self.instance_weight * _unit(f"instance:{instance_id}", self.dim)


def _read_u16(path: Path) -> np.ndarray:
    if not path.is_file():
        raise NotFound(f"{path}: label image is missing")
    return np.asarray(Image.open(path)).astype(np.int64)
