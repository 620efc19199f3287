"""Rigid motion between versions of a space and of one object: registration, trimmed ICP.

Two scans of a space are usually in different world frames (every capture starts its own),
so "moved" needs them in one frame: :func:`register_scenes` tries coarse candidates (the
identity, then principal-axis turns) and refines the best by trimmed ICP, so that what moved,
appeared or vanished falls in the trimmed tail. :func:`object_motion` estimates how one
object moved. docs/diff.md ("Registration") gives the details and the reasons.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from insitu.errors import ConfigError, ShapeError
from insitu.scene.scene import Scene
from insitu.threads import current_budget


@dataclass(frozen=True)
class Registration:
    """``T_old_new`` maps points of the new version into the old version's frame.

    Attributes:
        T_old_new: (4, 4) rigid transform.
        residual_m: RMS distance of the trimmed nearest-neighbour pairs after the fit.
        inlier_fraction: fraction of new points within 2 voxels of an old point.
        init: which coarse candidate won ("identity" or "pca:<n>").
        iterations: fine ICP iterations run.
    """

    T_old_new: np.ndarray
    residual_m: float
    inlier_fraction: float
    init: str
    iterations: int

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) new-frame points -> old frame."""
        return transform_points(self.T_old_new, points)

    def inverse_apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) old-frame points -> new frame."""
        return transform_points(invert(self.T_old_new), points)

    def to_dict(self) -> dict:
        angle = float(np.degrees(rotation_angle(self.T_old_new[:3, :3])))
        return {
            "T_old_new": np.round(self.T_old_new, 6).tolist(),
            "residual_m": round(self.residual_m, 5),
            "inlier_fraction": round(self.inlier_fraction, 4),
            "rotation_deg": round(angle, 3),
            "translation_m": np.round(self.T_old_new[:3, 3], 5).tolist(),
            "init": self.init,
            "iterations": self.iterations,
        }


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N, 3) points ``p`` moved by the (4, 4) rigid transform ``T``."""
    return np.asarray(p, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def invert(T: np.ndarray) -> np.ndarray:
    """The inverse of the (4, 4) rigid transform ``T``."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform minimising ``sum |T src_i - dst_i|^2`` (no reflection)."""
    cs, cd = src.mean(0), dst.mean(0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cd - R @ cs
    return T


def estimate_normals(
    points: np.ndarray, tree: cKDTree, *, k: int = 10, workers: int = 1
) -> np.ndarray:
    """(N, 3) unit normals of ``points``: the smallest principal axis of each point's k
    nearest neighbours among the points of ``tree``."""
    _, j = tree.query(points, k=min(k, tree.n), workers=workers)
    data = np.asarray(tree.data)
    nb = data[j] - data[j].mean(1, keepdims=True)
    _, V = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return V[:, :, 0]


def _point_to_plane_step(src: np.ndarray, dst: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """(4, 4) small rigid motion minimising ``sum ((T src_i - dst_i) . n_i)^2`` (linearised)."""
    A = np.hstack([np.cross(src, nrm), nrm])  # (n, 6): rotation (omega), translation
    b = np.einsum("ij,ij->i", dst - src, nrm)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_rotvec(x[:3]).as_matrix(), x[3:]
    return T


def rotation_angle(R: np.ndarray) -> float:
    """The angle, in radians, of the (3, 3) rotation ``R``."""
    return float(Rotation.from_matrix(R).magnitude())


def trimmed_icp(
    src: np.ndarray,
    tree: cKDTree,
    dst: np.ndarray,
    T: np.ndarray,
    *,
    trim: float,
    iters: int,
    tol_m: float,
    max_dist_m: float,
    normals: np.ndarray | None = None,
    workers: int = 1,
) -> tuple[np.ndarray, float, int]:
    """Refine ``T`` (src -> dst frame); return (T, trimmed RMS residual, iterations).

    Each step pairs every point with its nearest target point (pairs farther than
    ``max_dist_m`` count as that far and are never fitted), keeps the ``trim`` fraction of
    closest pairs and solves point-to-plane (with ``normals``) or point-to-point (Kabsch).
    """
    n_keep = max(3, int(trim * len(src)))
    it = 0
    while it < iters:
        it += 1
        moved = transform_points(T, src)
        d, j = tree.query(moved, k=1, distance_upper_bound=max_dist_m, workers=workers)
        keep = np.argpartition(d, n_keep - 1)[:n_keep]
        keep = keep[np.isfinite(d[keep])]
        if len(keep) < 6:
            break
        if normals is None:
            step = kabsch(moved[keep], dst[j[keep]])
        else:
            step = _point_to_plane_step(moved[keep], dst[j[keep]], normals[j[keep]])
        T = step @ T
        if np.linalg.norm(step[:3, 3]) < tol_m and rotation_angle(step[:3, :3]) < tol_m / 10.0:
            break
    d, _ = tree.query(
        transform_points(T, src), k=1, distance_upper_bound=max_dist_m, workers=workers
    )
    d = np.minimum(d, max_dist_m)
    rms = float(np.sqrt(np.mean(np.sort(d)[:n_keep] ** 2)))
    return T, rms, it


def _principal(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = p.mean(0)
    _, V = np.linalg.eigh(np.cov((p - c).T))
    return c, V[:, ::-1]  # columns by decreasing variance


def _candidates(src: np.ndarray, dst: np.ndarray) -> list[tuple[str, np.ndarray]]:
    cs, Vs = _principal(src)
    cd, Vd = _principal(dst)
    out = []
    n = 0
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = Vd[:, list(perm)] * np.array(signs)
            R = M @ Vs.T
            if np.linalg.det(R) < 0:
                continue
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, cd - R @ cs
            out.append((f"pca:{n}", T))
            n += 1
    return out


def _subsample(p: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``p`` itself when it has at most ``n`` rows, else ``n`` of them drawn without
    replacement."""
    return p if len(p) <= n else p[rng.choice(len(p), n, replace=False)]


def register_points(
    new_points: np.ndarray,
    old_points: np.ndarray,
    *,
    voxel_size_m: float,
    trim: float = 0.8,
    max_points: int = 20_000,
    coarse_points: int = 2_000,
    iters: int = 60,
    good_residual_voxels: float = 1.0,
    salient_new: np.ndarray | None = None,
    seed: int = 0,
) -> Registration:
    """Register ``new_points`` (N, 3) onto ``old_points`` (M, 3), metres.

    Args:
        voxel_size_m: the grid size (sets tolerances and the inlier radius).
        trim: fraction of closest pairs each ICP step fits.
        max_points, coarse_points: random subsample sizes (fine, coarse).
        good_residual_voxels: accept the identity start without trying others when its
            coarse residual is at most this many voxels (and, with ``salient_new``, at least
            half the salient points agree).
        salient_new: (N,) bool, new points that break the symmetry of the static frame
            (furniture: a box-shaped room matches itself turned by 180 degrees). Coarse
            candidates are ranked by the fraction of points within 1.5 voxels of the old
            cloud, of all points plus of the salient ones; the trimmed residual breaks ties.
    """
    for name, p in (("new_points", new_points), ("old_points", old_points)):
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 10:
            raise ShapeError(f"{name}: expected (N >= 10, 3), got {p.shape}")
    rng = np.random.default_rng(seed)

    # All old points in the tree (a thinned target would inflate every distance); the moving
    # side is subsampled.
    new_points = np.asarray(new_points, dtype=np.float64)
    src, dst = _subsample(new_points, max_points, rng), np.asarray(old_points, dtype=np.float64)
    tree = cKDTree(dst)
    csrc = _subsample(src, coarse_points, rng)
    csal = None
    if salient_new is not None and np.count_nonzero(salient_new) >= 10:
        csal = _subsample(new_points[np.asarray(salient_new, bool)], coarse_points, rng)
    tol, vs = 0.01 * voxel_size_m, voxel_size_m
    workers = current_budget()  # the queries of 20,000 points against the whole old version
    icp = dict(trim=trim, tol_m=tol, workers=workers)

    def inliers(T, p) -> float:
        moved = transform_points(T, p)
        d = tree.query(moved, k=1, distance_upper_bound=1.5 * vs, workers=workers)[0]
        return float(np.mean(np.isfinite(d)))

    def score(T) -> float:
        """Inlier fractions (within 1.5 voxels): all points, plus the salient ones."""
        return inliers(T, csrc) + (0.0 if csal is None else inliers(T, csal))

    best = None
    cands = [("identity", np.eye(4))]
    for i, (name, T0) in enumerate(cands):
        T, rms, _ = trimmed_icp(csrc, tree, dst, T0, iters=15, max_dist_m=20 * vs, **icp)
        key = (score(T), -rms)
        if best is None or key > best[2]:
            best = (name, T, key)
        settled = rms <= good_residual_voxels * vs and (csal is None or inliers(T, csal) >= 0.5)
        if i == 0 and not settled:
            cands.extend(_candidates(src, _subsample(dst, max_points, rng)))
    name, T, _ = best
    # Point-to-plane on the surfaces of the old version: walls and floor converge in a few
    # steps, where point-to-point crawls along them.
    moved = transform_points(T, src)
    used = np.unique(tree.query(moved, k=1, distance_upper_bound=20 * vs, workers=workers)[1])
    used = used[used < len(dst)]
    normals = np.zeros_like(dst)
    normals[used] = estimate_normals(dst[used], tree, workers=workers) if len(used) else 0.0
    T, rms, it = trimmed_icp(
        src, tree, dst, T, iters=iters, max_dist_m=5 * vs, normals=normals, **icp
    )
    # Point-to-point polish: on two voxel grids point-to-plane can stall a fraction of a
    # voxel off (staircase normals); pairing points directly snaps grid onto grid.
    T2, rms2, it2 = trimmed_icp(src, tree, dst, T, iters=iters, max_dist_m=2 * vs, **icp)
    if rms2 <= rms:
        T, rms, it = T2, rms2, it + it2
    d, _ = tree.query(transform_points(T, src), k=1, distance_upper_bound=2 * vs, workers=workers)
    inliers = float(np.mean(np.isfinite(d)))
    return Registration(T, rms, inliers, name, it)


def scene_points(scene: Scene) -> np.ndarray:
    """(N, 3) surface voxel centres in metres."""
    return np.asarray(scene.voxel_coords, dtype=np.float64) * scene.voxel_size_m


def register_scenes(old: Scene, new: Scene, **kwargs) -> Registration:
    """Register version ``new`` to version ``old`` on their surface voxels (docs/diff.md);
    the voxels of thing objects are the salient points. ``kwargs`` go to
    :func:`register_points`."""
    kwargs.setdefault("voxel_size_m", max(old.voxel_size_m, new.voxel_size_m))
    things = np.array([0] + [o.object_id for o in new.objects if not o.stuff])
    kwargs.setdefault("salient_new", np.isin(np.asarray(new.voxel_object), things[1:]))
    return register_points(scene_points(new), scene_points(old), **kwargs)


def up_axis(scene: Scene) -> np.ndarray:
    """(3,) unit "up": the floor's normal (pointing to the rest of the scene), else +z."""
    floor = [o for o in scene.objects if o.stuff and "floor" in o.class_name]
    if not floor:
        return np.array([0.0, 0.0, 1.0])
    f = max(floor, key=lambda o: o.n_voxels)
    p = (
        np.asarray(scene.voxel_coords)[np.asarray(scene.voxel_object) == f.object_id]
        * scene.voxel_size_m
    )
    if len(p) < 10:
        return np.array([0.0, 0.0, 1.0])
    c = p.mean(0)
    _, V = np.linalg.eigh(np.cov((p - c).T))
    n = V[:, 0]
    allc = (np.asarray(scene.voxel_coords) * scene.voxel_size_m).mean(0)
    return n if np.dot(allc - c, n) >= 0 else -n


def object_motion(
    old_pts: np.ndarray,
    new_pts: np.ndarray,
    *,
    up: np.ndarray,
    voxel_size_m: float,
    turns: int = 12,
    coarse_points: int = 300,
    seed: int = 0,
) -> np.ndarray:
    """(4, 4) rigid motion taking an object's old voxels onto its new ones (one frame).

    Tries ``turns`` rotations about ``up`` through the centroids, refines each by trimmed ICP
    (70 % of the pairs: the two scans see different parts) on at most ``coarse_points`` of
    each side, keeps the best and refines it on all the points (a chair's 12 starts on all
    its voxels cost most of a diff).
    """
    if len(old_pts) < 3 or len(new_pts) < 3:
        raise ConfigError("object_motion: need at least 3 points on each side")
    rng = np.random.default_rng(seed)
    old_c, new_c = _subsample(old_pts, coarse_points, rng), _subsample(new_pts, coarse_points, rng)
    tree_c = cKDTree(new_c)
    co, cn = old_pts.mean(0), new_pts.mean(0)
    axis = up / np.linalg.norm(up)
    icp = dict(trim=0.7, iters=30, tol_m=0.01 * voxel_size_m, max_dist_m=np.inf)
    best = None
    for k in range(turns):
        R = Rotation.from_rotvec(axis * (2 * np.pi * k / turns)).as_matrix()
        T0 = np.eye(4)
        T0[:3, :3], T0[:3, 3] = R, cn - R @ co
        T, rms, _ = trimmed_icp(old_c, tree_c, new_c, T0, **icp)
        if best is None or rms < best[1]:
            best = (T, rms)
    if len(old_c) == len(old_pts) and len(new_c) == len(new_pts):
        return best[0]
    return trimmed_icp(old_pts, cKDTree(new_pts), new_pts, best[0], **icp)[0]
