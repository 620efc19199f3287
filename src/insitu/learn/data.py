"""Training and inference graphs: voxel attributes grouped by object, random 30-voxel draws.

A :class:`GraphPool` holds node attributes of many groups (a group = one object's voxels,
or a remembered sample of them) and draws graphs: ``n_points`` voxels of one group picked
uniformly at random with replacement (so a 10-voxel fragment still gives a graph), a fresh
draw on every call. That is the paper's augmentation: an object is never seen twice as the
same graph.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from insitu.errors import ConfigError
from insitu.learn.core import NodeSpec
from insitu.scene.geometry import voxel_normals
from insitu.scene.scene import Scene


def node_attributes(scene: Scene, members: np.ndarray, nodes: NodeSpec) -> np.ndarray:
    """(n, A) float16 node attributes of the voxels ``members`` (indices) of one object.

    The offset is taken to the centroid of ``members``.
    """
    if scene.feature_dim != nodes.feature_dim:
        raise ConfigError(
            f"scene features are {scene.feature_dim}-d, expected {nodes.feature_dim}-d"
        )
    parts = [scene.voxel_features_at(members).astype(np.float32)]
    if nodes.use_color:
        parts.append(np.asarray(scene.voxel_color)[members].astype(np.float32) / 255.0 - 0.5)
    if nodes.use_normal:
        parts.append(voxel_normals(scene, members))
    if nodes.use_offset:
        p = np.asarray(scene.voxel_coords)[members].astype(np.float64) * scene.voxel_size_m
        parts.append((p - p.mean(0)).astype(np.float32))
    return np.concatenate(parts, axis=1).astype(np.float16)


def object_members(scene: Scene) -> dict[int, np.ndarray]:
    """Object id -> indices of its voxels, for every object of the scene."""
    vo = np.asarray(scene.voxel_object)
    order = np.argsort(vo, kind="stable")
    ids = vo[order]
    out = {}
    for o in scene.objects:
        lo, hi = np.searchsorted(ids, [o.object_id, o.object_id + 1])
        out[o.object_id] = order[lo:hi]
    return out


@dataclass
class GraphPool:
    """Groups of node attributes, each with a class index, to draw graphs from.

    Attributes:
        attrs: (M, A) float16 node attributes, groups stored contiguously.
        starts, counts: (G,) int64 row range of each group.
        classes: (G,) int64 class index of each group.
        tags: per group, where it came from (e.g. ``"v000/chair:0"``), for reports.
    """

    attrs: np.ndarray
    starts: np.ndarray
    counts: np.ndarray
    classes: np.ndarray
    tags: list[str]

    @staticmethod
    def build(groups: list[tuple[np.ndarray, int, str]]) -> GraphPool:
        """From ``(attrs (n, A), class index, tag)`` per group; empty groups are dropped."""
        groups = [g for g in groups if len(g[0]) > 0]
        if not groups:
            raise ConfigError("no voxels to draw graphs from")
        counts = np.array([len(g[0]) for g in groups], dtype=np.int64)
        return GraphPool(
            attrs=np.concatenate([g[0] for g in groups]).astype(np.float16),
            starts=np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64),
            counts=counts,
            classes=np.array([g[1] for g in groups], dtype=np.int64),
            tags=[g[2] for g in groups],
        )

    def __len__(self) -> int:
        return len(self.counts)

    def merged(self, other: GraphPool | None) -> GraphPool:
        if other is None or len(other) == 0:
            return self
        return GraphPool.build(self.groups() + other.groups())

    def groups(self) -> list[tuple[np.ndarray, int, str]]:
        return [
            (self.attrs[s : s + c], int(k), t)
            for s, c, k, t in zip(self.starts, self.counts, self.classes, self.tags, strict=True)
        ]

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (for ``np.savez``; no pickle)."""
        return {
            "attrs": self.attrs,
            "counts": self.counts,
            "classes": self.classes,
            "tags": np.array(self.tags, dtype=np.str_),
        }

    @staticmethod
    def from_arrays(d) -> GraphPool:
        counts = np.asarray(d["counts"], dtype=np.int64)
        if counts.sum() != len(d["attrs"]) or len(d["classes"]) != len(counts):
            raise ConfigError("graph memory: inconsistent arrays")
        return GraphPool(
            attrs=np.asarray(d["attrs"], dtype=np.float16),
            starts=np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64),
            counts=counts,
            classes=np.asarray(d["classes"], dtype=np.int64),
            tags=[str(t) for t in d["tags"]],
        )

    def subsample(
        self, rng: np.random.Generator, *, per_group: int, max_groups_per_class: int
    ) -> GraphPool:
        """At most ``per_group`` rows per group and the last ``max_groups_per_class`` groups
        of each class (the newest, when groups are appended in time order)."""
        keep: list[tuple[np.ndarray, int, str]] = []
        for cls in np.unique(self.classes):
            idx = np.flatnonzero(self.classes == cls)[-max_groups_per_class:]
            for g in idx:
                a = self.attrs[self.starts[g] : self.starts[g] + self.counts[g]]
                if len(a) > per_group:
                    a = a[np.sort(rng.choice(len(a), per_group, replace=False))]
                keep.append((a, int(cls), self.tags[g]))
        return GraphPool.build(keep)


class GraphSampler:
    """Draws graphs from a pool on a device, reproducibly from a seed."""

    def __init__(
        self, pool: GraphPool, nodes: NodeSpec, *, n_points: int, device, seed: int
    ) -> None:
        self.pool, self.nodes, self.n_points = pool, nodes, n_points
        self.device = torch.device(device)
        self.attrs = torch.from_numpy(pool.attrs).to(self.device)
        self.starts = torch.from_numpy(pool.starts)
        self.counts = torch.from_numpy(pool.counts)
        self.gen = torch.Generator().manual_seed(seed)

    def draw(self, groups: torch.Tensor, *, augment: bool = False) -> torch.Tensor:
        """(B, n_points, A) float32 graphs, one from each group index in ``groups`` (B,).

        With node offsets, each graph covers its object: ``CANDIDATES_PER_POINT * n_points``
        voxels drawn at random, then farthest-point sampling from a random one of them (a
        uniform draw of 30 voxels leaves parts of a large object out and repeats others).
        Without offsets the draw is uniform. ``augment``: a random rotation of the normals
        and offsets (one per graph).
        """
        n = self.n_points
        m = n * CANDIDATES_PER_POINT if self.nodes.use_offset else n
        u = torch.rand(len(groups), m, generator=self.gen, dtype=torch.float64)
        rows = self.starts[groups, None] + (u * self.counts[groups, None]).long()
        if m > n:  # only the candidates' offsets are read to choose; then the picked rows
            offsets = self.attrs[rows.to(self.device), self.nodes.offset_slice].float()
            rows = torch.gather(rows, 1, farthest_points(offsets, n, self.gen).cpu())
        x = self.attrs[rows.to(self.device)].float()
        geo = self.nodes.geometry_slice
        if augment and geo.stop > geo.start:
            rot = random_rotations(len(groups), self.gen).to(self.device)
            g = x[..., geo].reshape(len(groups), -1, 3) @ rot.transpose(1, 2)
            x[..., geo] = g.reshape(len(groups), n, -1)
        return x


CANDIDATES_PER_POINT = 4
"""Voxels drawn per graph node before farthest-point sampling picks the spread-out ones."""


def farthest_points(p: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """(B, n) indices into the M points of each (B, M, 3) set: farthest-point sampling from
    a random start (each point the farthest from those already picked). Computed in NumPy
    on the host: 30 small steps, where a device or a thread pool costs more per step than
    the arithmetic (the sets are a few hundred points)."""
    B, M, _ = p.shape
    start = torch.randint(M, (B,), generator=gen).numpy()
    pts = p.detach().cpu().float()
    # All pairwise squared distances at once (B x M x M, a few MB): each step then reads
    # one row per set instead of recomputing it from the coordinates. One fused product and
    # one in-place sum: the textbook sq_i + sq_j - 2 p_i.p_j made three B x M x M
    # temporaries, and their fresh pages cost 13 ms a draw against 0.6 ms now.
    sq = (pts * pts).sum(2)
    pair = torch.baddbmm(sq[:, None, :], pts, pts.transpose(1, 2), alpha=-2.0)
    pair = pair.add_(sq[:, :, None]).numpy()
    pick = np.empty((B, n), dtype=np.int64)
    dist = np.full((B, M), np.inf, dtype=np.float32)
    rows = np.arange(B)
    cur = start.astype(np.int64)
    for t in range(n):
        pick[:, t] = cur
        np.minimum(dist, pair[rows, cur], out=dist)
        cur = dist.argmax(1)
    return torch.from_numpy(pick).to(p.device)


def random_rotations(n: int, gen: torch.Generator) -> torch.Tensor:
    """(n, 3, 3) uniformly random rotations (QR of Gaussian matrices, sign-fixed)."""
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=gen))
    q = q * torch.sign(torch.diagonal(r, dim1=1, dim2=2))[:, None, :]
    det = torch.linalg.det(q)
    q[:, :, 0] *= det[:, None]
    return q
