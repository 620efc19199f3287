"""Over-segmentation of the surface: Felzenszwalb–Huttenlocher on the voxel adjacency graph.

The graph-based segmentation that ScanNet's segmentator runs on meshes, here on the 26-adjacent
surface voxels. An edge's weight is how different its two voxels look: the angle between
normals (concave creases, where an object stands on a support, count fully; convex ones, the
edges of one object, count less), colour, and the fused vision-language feature. Regions grow
while an edge is no heavier than the internal variation of both sides plus ``k / size``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from insitu.fusion.fp16 import from_half


@dataclass(frozen=True)
class SegmentConfig:
    """Weights of the edge terms and the segmentation's scale."""

    k: float = 1.5
    """Scale: larger gives larger segments (the threshold is ``k / region size``)."""
    convex_factor: float = 0.3
    """Normal differences across convex edges count this much (objects bend convexly)."""
    color_weight: float = 0.5
    """Weight of the RGB distance (0..1 over the colour cube's diagonal)."""
    feature_weight: float = 1.0
    """Weight of the feature distance ``(1 - cos) / 2``."""
    min_segment_area_m2: float = 0.01
    """Segments smaller than this are merged into their most similar neighbour."""


def edge_weights(
    points: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray,
    features: np.ndarray,
    edges: np.ndarray,
    config: SegmentConfig,
    feature_rows: np.ndarray | None = None,
) -> np.ndarray:
    """(E,) float32 dissimilarity of each edge's two voxels (see the module docstring).

    ``feature_rows``: (N,) the row of ``features`` of each voxel, when ``features`` is a
    table of rows shared by voxels (a scene's cells); None: a row per voxel."""
    # A slice of edges at a time: the per-edge float64 normals, offsets and colours of all
    # 1.4 M edges of a 2 cm room at once were 150 MB of temporaries.
    out = np.empty(len(edges), np.float32)
    for k in range(0, len(edges), _EDGE_SLICE):
        part = slice(k, k + _EDGE_SLICE)
        out[part] = _edge_weights(
            points, normals, colors, features, edges[part], config, feature_rows
        )
    return out


_EDGE_SLICE = 1 << 17


def _edge_weights(
    points, normals, colors, features, edges, config: SegmentConfig, feature_rows=None
) -> np.ndarray:
    i, j = edges[:, 0], edges[:, 1]
    ni, nj = normals[i], normals[j]
    w_normal = 1.0 - np.einsum("ij,ij->i", ni, nj)
    convex = np.einsum("ij,ij->i", nj - ni, points[j] - points[i]) > 0
    w_normal = np.where(convex, config.convex_factor * w_normal, w_normal)
    ci, cj = colors[i].astype(np.float32), colors[j].astype(np.float32)
    w_color = np.linalg.norm(ci - cj, axis=1) / (255.0 * np.sqrt(3.0))
    w_feature = np.zeros(len(edges), np.float32)
    if features is not None and config.feature_weight > 0:
        fi, fj = (i, j) if feature_rows is None else (feature_rows[i], feature_rows[j])
        if features.dtype == np.float16:  # numba has no fp16 on the CPU: read its bits
            dots = _rowdot_half(features.view(np.uint16), fi, fj)
        else:
            dots = _rowdot(features, fi, fj)
        w_feature = 0.5 * (1.0 - dots)
    return (w_normal + config.color_weight * w_color + config.feature_weight * w_feature).astype(
        np.float32
    )


@nb.njit(cache=True)
def _rowdot(F, i, j):
    out = np.empty(len(i), dtype=np.float32)
    for e in range(len(i)):
        s = np.float32(0.0)
        for d in range(F.shape[1]):
            s += np.float32(F[i[e], d]) * np.float32(F[j[e], d])
        out[e] = s
    return out


@nb.njit(cache=True)
def _rowdot_half(F_bits, i, j):
    out = np.empty(len(i), dtype=np.float32)
    for e in range(len(i)):
        s = np.float32(0.0)
        for d in range(F_bits.shape[1]):
            s += from_half(F_bits[i[e], d]) * from_half(F_bits[j[e], d])
        out[e] = s
    return out


@nb.njit(cache=True)
def _find(parent, x):
    root = x
    while parent[root] != root:
        root = parent[root]
    while parent[x] != root:
        nxt = parent[x]
        parent[x] = root
        x = nxt
    return root


@nb.njit(cache=True)
def _felzenszwalb(n, ei, ej, w, order, k, min_size):
    parent = np.arange(n)
    size = np.ones(n, dtype=np.int64)
    thresh = np.full(n, k, dtype=np.float64)
    for e in order:
        a = _find(parent, ei[e])
        b = _find(parent, ej[e])
        if a == b:
            continue
        if w[e] <= thresh[a] and w[e] <= thresh[b]:
            if size[a] < size[b]:
                a, b = b, a
            parent[b] = a
            size[a] += size[b]
            thresh[a] = w[e] + k / size[a]
    # Small regions join the neighbour across their lightest edge.
    for e in order:
        a = _find(parent, ei[e])
        b = _find(parent, ej[e])
        if a != b and (size[a] < min_size or size[b] < min_size):
            if size[a] < size[b]:
                a, b = b, a
            parent[b] = a
            size[a] += size[b]
    out = np.empty(n, dtype=np.int64)
    for x in range(n):
        out[x] = _find(parent, x)
    return out


def felzenszwalb(
    n: int, edges: np.ndarray, weights: np.ndarray, *, k: float, min_size: int
) -> np.ndarray:
    """(n,) int64 segment ids 0..S-1 of a graph's nodes (Felzenszwalb & Huttenlocher 2004).

    Args:
        n: number of nodes; edges: (E, 2) node pairs; weights: (E,) dissimilarities.
        k: scale (threshold ``k / size``); min_size: smaller regions are merged.
    """
    if n == 0:
        return np.zeros(0, np.int64)
    order = np.argsort(weights, kind="stable")
    roots = _felzenszwalb(
        n, edges[:, 0].astype(np.int64), edges[:, 1].astype(np.int64),
        weights.astype(np.float64), order, float(k), int(min_size),
    )  # fmt: skip
    return np.unique(roots, return_inverse=True)[1].astype(np.int64)
