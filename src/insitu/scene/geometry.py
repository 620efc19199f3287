"""Local geometry of the surface voxels: normals, 26-neighbour adjacency, the up direction."""

from __future__ import annotations

import weakref

import numpy as np
import torch

_AXES = np.eye(3, dtype=np.int64)
# The 13 offsets of the 26-neighbourhood that are lexicographically positive (each pair once).
_HALF_26 = (
    np.array([o for o in np.ndindex(3, 3, 3) if tuple(np.array(o) - 1) > (0, 0, 0)], dtype=np.int64)
    - 1
)


def surface_normals(volume, coords: np.ndarray) -> np.ndarray:
    """(N, 3) float32 unit normals of voxels (N, 3) int from the fused TSDF's gradient.

    The TSDF grows towards free space, so normals point out of the surface, towards where the
    camera stood. Central differences where both neighbours are observed, one-sided where only
    one is; zero rows where neither axis has an observed neighbour.
    """
    c = torch.as_tensor(np.asarray(coords, dtype=np.int64))
    tsdf = volume.tsdf().reshape(-1)
    weight = volume.weight.reshape(-1)

    def sample(cc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        idx = volume.flat_index(cc)
        ok = idx >= 0
        safe = idx.clamp(min=0)
        ok &= weight[safe] > 0
        return torch.where(ok, tsdf[safe], torch.zeros_like(tsdf[safe])), ok

    centre, _ = sample(c)
    grad = torch.zeros((len(c), 3), dtype=torch.float32)
    for a in range(3):
        e = torch.as_tensor(_AXES[a])
        plus, ok_p = sample(c + e)
        minus, ok_m = sample(c - e)
        both = ok_p & ok_m
        grad[:, a] = torch.where(
            both,
            (plus - minus) / 2,
            torch.where(ok_p, plus - centre, torch.where(ok_m, centre - minus, 0.0)),
        ).cpu()
    return torch.nn.functional.normalize(grad, dim=1).numpy().astype(np.float32)


def voxel_edges(coords: np.ndarray) -> np.ndarray:
    """(E, 2) int64 index pairs (i < j by construction of the offsets) of 26-adjacent voxels
    among ``coords`` (N, 3) int."""
    coords = np.asarray(coords, dtype=np.int64)
    if len(coords) == 0:
        return np.zeros((0, 2), np.int64)
    lo = coords.min(0) - 1
    dims = coords.max(0) - lo + 2

    def pack(c: np.ndarray) -> np.ndarray:
        c = c - lo
        return (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]

    keys = pack(coords)
    order = np.argsort(keys)
    sk = keys[order]
    out = []
    for off in _HALF_26:
        q = pack(coords + off)
        pos = np.clip(np.searchsorted(sk, q), 0, len(sk) - 1)
        hit = sk[pos] == q
        src = np.flatnonzero(hit)
        out.append(np.stack([src, order[pos[hit]]], axis=1))
    return np.concatenate(out)


def up_direction(normals: np.ndarray, view_down_sum: np.ndarray | None) -> np.ndarray:
    """(3,) unit vector against gravity.

    The prior is the mean image-down axis of the cameras (a device is held roughly upright);
    without one, +z. Level surfaces (floors, table tops, ceilings with their sign flipped)
    are the densest direction of surface normals within 45 degrees of the prior, found on a
    histogram over the sphere; the estimate is then refined to the mean normal of the
    surfaces within 15 degrees of it. The hand is only roughly upright (and a roll-pitch-yaw
    sweep less so); level surfaces are level to the scanner's pose accuracy.
    """
    prior = np.asarray(view_down_sum if view_down_sum is not None else (0, 0, 0), np.float64)
    up = -prior / np.linalg.norm(prior) if np.linalg.norm(prior) > 0 else np.array([0, 0, 1.0])
    n = np.asarray(normals, dtype=np.float64)
    n = n[np.linalg.norm(n, axis=1) > 0.5]
    if len(n) >= 50:
        dirs = _sphere_points(600)
        sample = n[:: max(1, len(n) // 20000)]  # an even subsample bounds the memory
        counts = np.bincount(np.argmax(sample @ dirs.T, axis=1), minlength=len(dirs))
        near = dirs @ dirs.T > np.cos(np.radians(10))
        density = near.astype(np.float64) @ counts
        density[dirs @ up < np.cos(np.radians(45))] = -1
        if density.max() > 0:
            up = dirs[int(np.argmax(density))]
    for max_deg in (15.0, 10.0):
        cos = n @ up
        facing = np.abs(cos) > np.cos(np.radians(max_deg))
        if facing.sum() < 50:
            break
        m = (n[facing] * np.sign(cos[facing])[:, None]).sum(0)
        up = m / np.linalg.norm(m)
    return up


def _sphere_points(n: int) -> np.ndarray:
    """(n, 3) nearly uniform unit vectors (a Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z**2)
    phi = np.pi * (1 + 5**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


_VOXEL_NORMALS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def voxel_normals(scene) -> np.ndarray:
    """(N, 3) float32 unit surface normal at each surface voxel of ``scene``.

    A voxel takes the area-weighted normal of its nearest mesh vertex (marching cubes
    orients every face the same way against the TSDF's sign, so normals are consistent
    across versions); a scene without faces gives zeros. Computed once per scene object:
    a scene is read-only once built.
    """
    cached = _VOXEL_NORMALS.get(scene)
    if cached is not None:
        return cached
    from scipy.spatial import cKDTree

    mesh = scene.mesh
    n = len(scene.voxel_coords)
    if mesh.n_faces == 0 or n == 0:
        out = np.zeros((n, 3), np.float32)
    else:
        vn = np.asarray(mesh.to_trimesh().vertex_normals, dtype=np.float32)
        centres = np.asarray(scene.voxel_coords, dtype=np.float64) * scene.voxel_size_m
        _, nearest = cKDTree(np.asarray(mesh.vertices)).query(centres, k=1)
        out = np.ascontiguousarray(vn[nearest])
    _VOXEL_NORMALS[scene] = out
    return out
