"""Reconstruction accuracy and completeness against the exact ground-truth surfaces."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from insitu.capture.base import CaptureReader
from insitu.scene.mesh import Mesh
from insitu.synth import Room, sample_surface, surface_distance


def observed_mask(
    points: np.ndarray, reader: CaptureReader, *, tol_m: float, max_frames: int = 60
) -> np.ndarray:
    """(N,) True for points some frame of the capture saw (depth agrees within ``tol_m``)."""
    seen = np.zeros(len(points), dtype=bool)
    n = len(reader)
    for k in np.unique(np.linspace(0, n - 1, min(n, max_frames)).astype(int)):
        f = reader.frame(int(k))
        if f is None:
            continue
        T = np.linalg.inv(f.T_world_cam)
        cam = points @ T[:3, :3].T + T[:3, 3]
        z = cam[:, 2]
        zs = np.where(z > 1e-6, z, 1.0)
        u = np.rint(f.K_depth[0, 0] * cam[:, 0] / zs + f.K_depth[0, 2]).astype(np.int64)
        v = np.rint(f.K_depth[1, 1] * cam[:, 1] / zs + f.K_depth[1, 2]).astype(np.int64)
        h, w = f.depth.shape
        ok = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = np.zeros(len(points), dtype=np.float32)
        d[ok] = f.depth[v[ok], u[ok]]
        seen |= ok & (d > 0) & (np.abs(d - z) < tol_m)
    return seen


def reconstruction_metrics(
    mesh: Mesh,
    room: Room,
    reader: CaptureReader,
    *,
    voxel_m: float,
    n_samples: int = 100_000,
    seed: int = 0,
) -> dict:
    """Accuracy (mesh -> GT) and completeness (observed GT -> mesh), mean distances in mm.

    Accuracy is exact (analytic distance to the GT primitives). Completeness only counts GT
    surface that a frame of the capture observed: the metric measures the reconstruction,
    not the camera path. ``completion_ratio``: share of that surface within one voxel.
    """
    if mesh.n_faces == 0:
        return {"available": False, "reason": "empty mesh"}
    rng = np.random.default_rng(seed)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    mesh_pts = trimesh.sample.sample_surface(tm, n_samples, seed=rng)[0]
    acc = surface_distance(room, mesh_pts)
    gt_pts, _ = sample_surface(room, n_samples, rng)
    seen = observed_mask(gt_pts, reader, tol_m=2 * voxel_m)
    # Distance to the mesh, approximated by the nearest of dense surface samples: at a 4 mm
    # spacing the expected overestimate is about 2 mm.
    n_dense = int(np.clip(tm.area / 0.004**2, n_samples, 3_000_000))
    dense = trimesh.sample.sample_surface(tm, n_dense, seed=rng)[0]
    comp = cKDTree(dense).query(gt_pts[seen], workers=-1)[0]
    return {
        "available": True,
        "accuracy_mm": 1000 * float(acc.mean()),
        "accuracy_median_mm": 1000 * float(np.median(acc)),
        "completeness_mm": 1000 * float(comp.mean()),
        "completeness_median_mm": 1000 * float(np.median(comp)),
        "completion_ratio": float(np.mean(comp < voxel_m)),
        "observed_gt_fraction": float(seen.mean()),
    }
