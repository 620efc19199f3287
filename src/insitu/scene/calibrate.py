"""Calibrated zero-shot class probabilities: the scene's own class prior divided out.

A zero-shot classifier's probabilities carry a class prior that has nothing to do with the
scene: some prompts sit close to every image feature (in the offline bridge's space "a photo
of a picture" scores highest on 81 % of the cells of a room that has no picture), so a plain
argmax hands most of the room to one "hub" class. Dividing each class's probability by its
mean over the scene's surface,

    q(c | v) = p(c | v) / pi_c / sum_k p(k | v) / pi_k,    pi_c = mean_v p(c | v),

is Bayes' rule with the classifier's effective prior ``pi`` replaced by a uniform one (the
label-shift correction of Saerens et al., 2002): a class wins a voxel only where it is more
likely than it is on average, so a hub no longer wins everywhere, and evidence that is the
same for every class stays flat (and unlabelled, see :func:`confident_class`). It needs no
ground truth, no constant per scene, and works for any encoder or segmenter.
"""

from __future__ import annotations

import numpy as np

_ROWS = 8192
"""Rows computed at a time: float64 temporaries of a scene's (N, C) probabilities would be
several times the probabilities themselves (hundreds of MB at 2 cm)."""


def class_prior(probs: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(C,) mean class probability over rows (weighted), the classifier's effective prior."""
    probs = np.asarray(probs)
    total, w_total, seen = np.zeros(probs.shape[1]), 0.0, False
    for i in range(0, len(probs), _ROWS):
        p = probs[i : i + _ROWS].astype(np.float64)
        w = np.ones(len(p)) if weights is None else np.asarray(weights[i : i + _ROWS], np.float64)
        has = p.sum(1) > 0
        seen |= bool(has.any())
        total += (p[has] * w[has, None]).sum(0)
        w_total += w[has].sum()
    if not seen:
        return np.full(probs.shape[1], 1.0 / probs.shape[1])
    return np.maximum(total / max(w_total, 1e-12), 1e-6)


def calibrate(probs: np.ndarray, prior: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
    """(N, C) float32 probabilities with ``prior`` divided out and rows renormalised (rows
    that were all zero stay zero). ``out``: where to write them, e.g. ``probs`` itself (each
    slice of rows is read before it is written), a float32 array of the same shape."""
    probs = np.asarray(probs)
    if out is None:
        out = np.empty(probs.shape, dtype=np.float32)
    elif out.shape != probs.shape or out.dtype != np.float32:
        raise ValueError(f"out must be float32 {probs.shape}, got {out.dtype} {out.shape}")
    for i in range(0, len(probs), _ROWS):
        q = probs[i : i + _ROWS].astype(np.float64) / prior[None, :]
        s = q.sum(1, keepdims=True)
        out[i : i + _ROWS] = np.where(s > 0, q / np.maximum(s, 1e-30), 0.0)
    return out


def confident_class(q: np.ndarray, *, min_ratio: float, allowed: np.ndarray | None = None):
    """(N,) int64 argmax class of calibrated rows, -1 where the best allowed class is not at
    least ``min_ratio`` times the uniform level ``1 / C`` (evidence too weak to name)."""
    q = np.asarray(q)
    out = np.empty(len(q), dtype=np.int64)
    for i in range(0, len(q), _ROWS):
        part = q[i : i + _ROWS].astype(np.float64)
        if allowed is not None:
            part = np.where(allowed[None, :], part, -1.0)
        best = part.argmax(1)
        top = part[np.arange(len(part)), best]
        out[i : i + _ROWS] = np.where(top >= min_ratio / q.shape[1], best, -1)
    return out
