"""Evidence that two objects of two versions are the same object: the model and three cues.

Four distances between an old and a new object (the in-situ model's, the fused features',
the colours', the extents'), each divided by how different two different objects of the old
version are by that cue and combined by their median: a weak encoder, or one cue that is
off, does not decide alone, and the thresholds hold for any encoder since the scales come
from the scan. docs/diff.md ("Evidence") defines the cues and gives the reasons.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from insitu.scene.scene import Scene

CUES = ("model", "feature", "color", "shape")
"""The pieces of evidence, in the order of :attr:`Evidence.cues`."""
COLOR_BINS = 4
"""Histogram bins per RGB channel."""


@dataclass(frozen=True)
class ObjectShape:
    """What the cues compare of one object.

    Attributes:
        key: the object's key in its scene.
        points: (n, 3) voxel centres in metres (its scene's frame).
        feature: (D,) unit mean of its voxel features (zeros if none was ever sampled).
        color_hist: (COLOR_BINS**3,) normalised colour histogram.
        extents: (3,) principal extents in metres, largest first (4 standard deviations,
            about the full width of a uniform surface).
        voxel_features, voxel_colors: (n, D) and (n, 3) per voxel, for :func:`crop` (None
            when not kept).
    """

    key: str
    points: np.ndarray
    feature: np.ndarray
    color_hist: np.ndarray
    extents: np.ndarray
    voxel_features: np.ndarray | None = None
    voxel_colors: np.ndarray | None = None

    @property
    def n_voxels(self) -> int:
        return len(self.points)


def describe(scene: Scene, members: dict[int, np.ndarray], keys: list[str]) -> list[ObjectShape]:
    """:class:`ObjectShape` of the objects ``keys`` of ``scene`` (``members``: object id ->
    voxel indices, as :func:`insitu.learn.data.object_members`)."""
    out = []
    coords = np.asarray(scene.voxel_coords)
    colors = np.asarray(scene.voxel_color)
    for key in keys:
        rows = members[scene.object(key).object_id]
        p = coords[rows].astype(np.float64) * scene.voxel_size_m
        feats = scene.voxel_features_at(rows)
        out.append(_shape(key, p, feats, colors[rows], scene.voxel_size_m))
    return out


def _shape(key: str, p: np.ndarray, feats: np.ndarray, colors: np.ndarray, vs: float):
    f = feats.astype(np.float32).sum(0)
    f /= max(float(np.linalg.norm(f)), 1e-12)
    q = (colors.astype(np.int64) * COLOR_BINS) // 256
    h = np.bincount(
        (q[:, 0] * COLOR_BINS + q[:, 1]) * COLOR_BINS + q[:, 2], minlength=COLOR_BINS**3
    ).astype(np.float64)
    h /= max(h.sum(), 1.0)
    if len(p) >= 3:
        ev = np.linalg.eigvalsh(np.cov((p - p.mean(0)).T))[::-1]
        ext = 4.0 * np.sqrt(np.clip(ev, 0.0, None))
    else:
        ext = np.zeros(3)
    ext = np.maximum(ext, vs)  # a flat object is still a voxel thick
    return ObjectShape(key, p, f, h, ext, feats, colors)


def crop(shape: ObjectShape, keep: np.ndarray, voxel_size_m: float) -> ObjectShape:
    """The part ``keep`` ((n,) bool) of an object, described anew (needs its per-voxel
    arrays)."""
    if shape.voxel_features is None or shape.voxel_colors is None:
        raise ValueError(f"{shape.key}: no per-voxel features and colours to crop")
    return _shape(
        shape.key, shape.points[keep], shape.voxel_features[keep], shape.voxel_colors[keep],
        voxel_size_m,
    )  # fmt: skip


def merged_shape(parts: list[ObjectShape], key: str) -> ObjectShape:
    """The shape of several objects taken as one (pieces of one object cut apart)."""
    w = np.array([x.n_voxels for x in parts], dtype=np.float64)
    p = np.concatenate([x.points for x in parts])
    f = (w[:, None] * np.stack([x.feature for x in parts])).sum(0)
    f /= max(float(np.linalg.norm(f)), 1e-12)
    h = (w[:, None] * np.stack([x.color_hist for x in parts])).sum(0) / w.sum()
    ev = np.linalg.eigvalsh(np.cov((p - p.mean(0)).T))[::-1] if len(p) >= 3 else np.zeros(3)
    ext = np.maximum(
        4.0 * np.sqrt(np.clip(ev, 0.0, None)), np.stack([x.extents for x in parts]).min()
    )
    kept = all(x.voxel_features is not None and x.voxel_colors is not None for x in parts)
    return ObjectShape(
        key, p, f.astype(np.float32), h, ext,
        np.concatenate([x.voxel_features for x in parts]) if kept else None,
        np.concatenate([x.voxel_colors for x in parts]) if kept else None,
    )  # fmt: skip


def cue_distances(a: list[ObjectShape], b: list[ObjectShape]) -> np.ndarray:
    """(3, len(a), len(b)) raw ``feature``, ``color`` and ``shape`` distances."""
    fa = np.stack([x.feature for x in a])
    fb = np.stack([x.feature for x in b])
    feature = np.clip(1.0 - fa @ fb.T, 0.0, 2.0)
    ha = np.sqrt(np.stack([x.color_hist for x in a]))
    hb = np.sqrt(np.stack([x.color_hist for x in b]))
    color = np.sqrt(np.clip(1.0 - ha @ hb.T, 0.0, 1.0))  # Hellinger
    ea = np.log(np.stack([x.extents for x in a]))
    eb = np.log(np.stack([x.extents for x in b]))
    shape = np.abs(ea[:, None, :] - eb[None, :, :]).mean(2)
    return np.stack([feature, color, shape])


@dataclass(frozen=True)
class Evidence:
    """Scaled distances between old (remembered) and new objects.

    Attributes:
        old_keys, new_keys: the rows and columns.
        cues: (len(CUES), n_old, n_new) scaled distances (1 = as different as two
            different objects of the old version).
        scales: (len(CUES),) the raw distance each cue was divided by.
    """

    old_keys: list[str]
    new_keys: list[str]
    cues: np.ndarray
    scales: np.ndarray

    @property
    def combined(self) -> np.ndarray:
        """(n_old, n_new) median of the scaled cue distances."""
        return np.median(self.cues, axis=0)

    def explain(self, i: int, j: int) -> dict[str, float]:
        """The scaled cues and their median for row ``i`` and column ``j``."""
        out = {c: round(float(self.cues[k, i, j]), 4) for k, c in enumerate(CUES)}
        out["combined"] = round(float(self.combined[i, j]), 4)
        return out


def evidence_scales(
    old: list[ObjectShape], references: list[ObjectShape], model_scale: float
) -> np.ndarray:
    """(len(CUES),) what each cue's distance is divided by: ``model_scale`` for the model,
    and for the others the median distance between the ``old`` objects and the other
    objects of their version in ``references`` (which may hold ``old`` themselves: an
    object is not compared with itself)."""
    scales = np.ones(len(CUES))
    scales[0] = model_scale
    if old and references:
        between = cue_distances(old, references)
        own = np.array([[x.key == r.key for r in references] for x in old])
        for k in range(3):
            d = between[k][~own]
            if d.size:
                scales[k + 1] = float(np.median(d))
    return np.maximum(scales, 1e-6)


def gather_evidence(
    old: list[ObjectShape],
    new: list[ObjectShape],
    references: list[ObjectShape],
    model_distance: np.ndarray,
    model_scale: float,
    *,
    scales: np.ndarray | None = None,
) -> Evidence:
    """Scaled evidence between ``old`` and ``new`` objects.

    Args:
        old: the remembered objects (old version); new: candidate objects (new version).
        references: objects of the old version (they set the scales; ``old`` among them).
        model_distance: (n_old, n_new) the model's distance of each new object to each
            old object's class.
        model_scale: the model's distance between different training objects.
        scales: :func:`evidence_scales` computed once for several calls (then
            ``references`` and ``model_scale`` are not used).
    """
    if scales is None:
        scales = evidence_scales(old, references, model_scale)
    raw = cue_distances(old, new)
    cues = np.concatenate([np.asarray(model_distance)[None], raw]) / scales[:, None, None]
    return Evidence([x.key for x in old], [x.key for x in new], cues, scales)


__all__ = [
    "CUES",
    "Evidence",
    "ObjectShape",
    "crop",
    "cue_distances",
    "describe",
    "evidence_scales",
    "gather_evidence",
    "merged_shape",
]
