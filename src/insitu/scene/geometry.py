"""Local geometry of the surface voxels: normals, 26-neighbour adjacency, the up direction."""

from __future__ import annotations

import weakref

import numpy as np

from insitu.threads import current_budget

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
    import torch  # the volume's tables are torch's (a search, which loads this, has none)

    c = torch.as_tensor(np.asarray(coords, dtype=np.int64))
    # The TSDF at the sampled voxels only (the volume's whole table was 40 MB at 2 cm, at
    # the peak of building a scene); the same quotient as Volume.tsdf.
    tsdf_sum = volume.tsdf_sum.reshape(-1)
    weight = volume.weight.reshape(-1)

    def sample(cc):
        idx = volume.flat_index(cc)
        ok = idx >= 0
        safe = idx.clamp(min=0)
        w = weight[safe]
        ok &= w > 0
        value = tsdf_sum[safe] / w.clamp(min=1e-12)
        return torch.where(ok, value, torch.zeros_like(value)), ok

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
        # The nearest direction of each normal, a slice at a time (20,000 x 600 float64
        # dot products at once were a 96 MB temporary).
        nearest = np.concatenate(
            [
                np.argmax(part @ dirs.T, axis=1)
                for part in np.array_split(sample, 1 + len(sample) // 2048)
            ]
        )
        counts = np.bincount(nearest, minlength=len(dirs))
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


_NORMAL_INDEX: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""Scene -> (its mesh's vertex normals, a KD-tree of its vertices), built on first use."""


def voxel_normals(scene, members: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) float32 unit surface normal at each surface voxel of ``scene``, or at the
    voxels ``members`` (indices) only.

    A voxel takes the area-weighted normal of its nearest mesh vertex (marching cubes
    orients every face the same way against the TSDF's sign, so normals are consistent
    across versions); a scene without faces gives zeros. The vertex normals and their
    KD-tree are built once per scene object (a scene is read-only once built); the voxels
    are looked up as asked, so a diff that draws its objects' graphs pays for their few
    thousand voxels, not for the walls' and floor's hundred thousand (0.23 s of room 42's
    first diff).
    """
    n = len(scene.voxel_coords) if members is None else len(members)
    mesh = scene.mesh
    if mesh.n_faces == 0 or n == 0:
        return np.zeros((n, 3), np.float32)
    index = _NORMAL_INDEX.get(scene)
    if index is None:
        from scipy.spatial import cKDTree

        vn = vertex_normals(mesh.vertices, mesh.faces)
        index = _NORMAL_INDEX[scene] = (vn, cKDTree(np.asarray(mesh.vertices)))
    vn, tree = index
    coords = np.asarray(scene.voxel_coords)
    if members is not None:
        coords = coords[np.asarray(members)]
    centres = coords.astype(np.float64) * scene.voxel_size_m
    _, nearest = tree.query(centres, k=1, workers=current_budget())
    return np.ascontiguousarray(vn[nearest])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float32 unit area-weighted vertex normals: the sum over each vertex's faces of
    their cross products (twice the face's area along its normal); zeros for a vertex with
    no face of non-zero area. Summed by ``bincount``, 15 times faster than building a
    trimesh for its angle-weighted normals (1.4 s for a 3 cm room's 324k faces)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    corners = f.ravel()
    acc = np.stack(
        [np.bincount(corners, np.repeat(cross[:, c], 3), minlength=len(v)) for c in range(3)],
        axis=1,
    )
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    return (acc / np.where(norm > 0, norm, 1.0)).astype(np.float32)


def gravity_rotation(up: np.ndarray | None, target: tuple[float, float, float]) -> np.ndarray:
    """(3, 3) the smallest rotation ``R`` with ``R @ up = target`` (both unit vectors):
    world coordinates into a gravity-aligned frame. Identity when ``up`` is None."""
    b = np.asarray(target, dtype=np.float64)
    if up is None:
        return np.eye(3)
    a = np.asarray(up, dtype=np.float64)
    a = a / np.linalg.norm(a)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-9:  # opposite: half a turn about any axis perpendicular to both
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def upright_box(points: np.ndarray, up: np.ndarray) -> dict[str, list]:
    """The smallest box around ``points`` (N, 3) metres that stands upright on gravity: its
    third axis is ``up``, the other two the sides of the smallest-area rectangle around the
    points seen from above (rotating calipers on their convex hull).

    Returns ``{"center": [3], "size": [3], "axes": [[3], [3], [3]]}``: world centre, the
    extents along the axes (the longer horizontal side first, height last) and the axes as
    world unit vectors (rows; right-handed).
    """
    from scipy.spatial import ConvexHull, QhullError

    p = np.asarray(points, dtype=np.float64)
    z = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    e1 = np.cross(z, [1.0, 0, 0] if abs(z[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(z, e1)
    flat = np.stack([p @ e1, p @ e2], axis=1)
    try:
        hull = flat[ConvexHull(flat).vertices]
    except (QhullError, ValueError):  # fewer than 3 points, or all on a line
        hull = flat
    edges = np.diff(np.vstack([hull, hull[:1]]), axis=0)
    angles = np.unique(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2))
    if len(angles) == 0:
        angles = np.zeros(1)
    cos, sin = np.cos(angles), np.sin(angles)
    u = hull @ np.stack([cos, sin])  # (H, A): coordinates along each candidate side
    w = hull @ np.stack([-sin, cos])
    areas = np.ptp(u, axis=0) * np.ptp(w, axis=0)
    k = int(np.argmin(areas))
    ax_u = cos[k] * e1 + sin[k] * e2
    ax_w = -sin[k] * e1 + cos[k] * e2
    lo = np.array([u[:, k].min(), w[:, k].min(), (p @ z).min()])
    hi = np.array([u[:, k].max(), w[:, k].max(), (p @ z).max()])
    size, mid = hi - lo, (hi + lo) / 2
    axes = [ax_u, ax_w, z]
    if size[1] > size[0]:  # longer side first; the swap keeps the axes right-handed
        axes, size, mid = [ax_w, -ax_u, z], size[[1, 0, 2]], np.array([mid[1], -mid[0], mid[2]])
    center = mid[0] * axes[0] + mid[1] * axes[1] + mid[2] * axes[2]
    return {
        "center": [round(float(v), 5) for v in center],
        "size": [round(float(v), 5) for v in size],
        "axes": [[round(float(v), 6) for v in a] for a in axes],
    }


def box_corners(box: dict) -> np.ndarray:
    """(8, 3) world corners of a box from :func:`upright_box`."""
    axes = np.asarray(box["axes"], dtype=np.float64)
    half = np.asarray(box["size"], dtype=np.float64) / 2
    signs = np.array(list(np.ndindex(2, 2, 2)), dtype=np.float64) * 2 - 1
    return np.asarray(box["center"], dtype=np.float64) + (signs * half) @ axes


def vertex_sources(p: np.ndarray, coords: np.ndarray, has_feature: np.ndarray) -> np.ndarray:
    """(V,) the surface voxel each vertex takes its attributes from (-1: none): the nearest
    corner of its cell that carries a feature, else the nearest such voxel within
    ``_REACH_VOXELS``. Feature, class and object all come from this one voxel, so a vertex
    with a class always has a feature too.
    """
    from scipy.spatial import cKDTree

    idx, dist = _corner_table(p, coords)
    idx = np.where((idx >= 0) & has_feature[np.maximum(idx, 0)], idx, -1)
    nearest = _nearest_corner(idx, dist)
    del idx, dist
    orphan = np.flatnonzero(nearest < 0)
    sources = np.flatnonzero(has_feature)
    if len(orphan) and len(sources):
        d, j = cKDTree(coords[sources]).query(p[orphan], distance_upper_bound=_REACH_VOXELS)
        found = np.isfinite(d)
        nearest[orphan[found]] = sources[j[found]]
    return nearest


_REACH_VOXELS = 2.0
"""A vertex farther than this (in voxels) from every surface voxel with a feature gets none."""


def _corner_table(p: np.ndarray, coords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For continuous voxel-unit points (V, 3): the 8 integer voxel corners of each point's
    cell as indices into ``coords`` (V, 8; -1 where a corner is not a surface voxel) and
    their distances (V, 8)."""
    V = len(p)
    idx = np.full((V, 8), -1, dtype=np.int64)
    dist = np.empty((V, 8), dtype=np.float64)
    offs = np.array(list(np.ndindex(2, 2, 2)))
    search = None
    if len(coords) and V:
        lo = coords.min(0).astype(np.int64) - 1
        dims = coords.max(0).astype(np.int64) - lo + 2

        def pack(c):
            c = np.clip(c - lo, 0, dims - 1)
            return (c[..., 0] * dims[1] + c[..., 1]) * dims[2] + c[..., 2]

        keys = pack(coords.astype(np.int64))
        order = np.argsort(keys)
        search = (lo, dims, pack, keys[order], order)
    # A slice of points at a time: the (V, 8, 3) corner and offset tables of a 2 cm room's
    # 100k vertices were a dozen temporaries of 20 MB each.
    for k in range(0, V, _CORNER_SLICE):
        part = slice(k, k + _CORNER_SLICE)
        base = np.floor(p[part]).astype(np.int64)
        corners = base[:, None, :] + offs[None]
        dist[part] = np.linalg.norm(corners - p[part][:, None, :], axis=2)
        if search is not None:
            lo, dims, pack, sk, order = search
            inside = np.all((corners >= lo) & (corners < lo + dims), axis=2)
            q = pack(corners)
            pos = np.clip(np.searchsorted(sk, q), 0, len(sk) - 1)
            found = (sk[pos] == q) & inside
            idx[part] = np.where(found, order[pos], -1)
    return idx, dist


_CORNER_SLICE = 16384


def _nearest_corner(idx: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(V,) index of the nearest surface-voxel corner (-1 when none)."""
    d = np.where(idx >= 0, dist, np.inf)
    best = d.argmin(1)
    out = idx[np.arange(len(idx)), best]
    out[~np.isfinite(d.min(1))] = -1
    return out
