"""The room's structure found geometrically: floor, walls and ceiling against the up direction.

Open-vocabulary encoders see objects, not the planes between them (an ImageNet classifier has
no "floor"); geometry finds those planes reliably:

- **floor**: the lowest level where a large area of surface faces up, well below the cameras;
- **ceiling**: the highest level where a large area faces down, above the cameras;
- **walls**: large vertical planes (a Hough vote over normal azimuth and offset) that are tall
  and bound the room: almost nothing was seen behind them.

Every threshold is in metres or square metres (a room's scale), never in voxels, so it holds
at any voxel size and on synthetic and real rooms alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from insitu.models.vocabulary import Vocabulary

NONE, FLOOR, WALL, CEILING = 0, 1, 2, 3
ROLES = {FLOOR: "floor", WALL: "wall", CEILING: "ceiling"}


def role_classes(vocab: Vocabulary) -> dict[int, np.ndarray]:
    """Vocabulary classes per structure role: names that are the role word or start with it
    (COCO's "floor-wood", "wall-brick", "ceiling-merged")."""
    out = {}
    for r, word in ROLES.items():
        out[r] = np.array(
            [
                i
                for i, name in enumerate(vocab.names)
                if name.lower().split("-")[0].split(" ")[0] == word
            ],
            dtype=np.int64,
        )
    return out


@dataclass(frozen=True)
class StructureConfig:
    """How the room's structure is found."""

    min_plane_area_m2: float = 0.5
    """A floor or ceiling level needs at least this much facing area."""
    min_wall_area_m2: float = 0.8
    """A wall needs at least this much area on its plane."""
    min_wall_height_m: float = 1.0
    """...and must span at least this much height (furniture fronts are lower)."""
    max_behind_fraction: float = 0.05
    """...and at most this fraction of the surface seen within its extent may lie behind it
    (a cabinet front has the wall behind it; a wall has nothing)."""
    tall_wall_m: float = 1.8
    """A vertical plane spanning this much height is a wall whatever lies behind it (the
    other side of an inner wall is seen when a scan crosses rooms)."""
    max_furniture_depth_m: float = 1.0
    """A vertical plane parallel to a wall, overlapping it and standing in front of it (into
    the room) by more than twice the tolerance and at most this much, is furniture against
    the wall (a row of cabinet fronts, a bookshelf, a curtain), not a wall: a room's walls are
    its outermost vertical planes. (An inner wall seen across a room is farther off.)"""
    floor_below_cameras_m: float = 0.6
    """The floor lies at least this far below the mean camera height (a table top is
    closer); the ceiling at least this far above it."""
    level_tolerance_m: float = 0.03
    """Half thickness of a floor/ceiling level and of a wall plane (noise and voxel size)."""
    horizontal_deg: float = 25.0
    """Normals within this angle of up (down) face up (down)."""
    vertical_deg: float = 20.0
    """Normals within this angle of horizontal belong to vertical surfaces."""


@dataclass(frozen=True)
class Plane:
    """A structure plane: points ``p`` on it have ``p @ normal - offset`` near 0; the normal
    points into the room."""

    role: int
    normal: np.ndarray
    offset: float
    extent: tuple[float, float] | None = None
    """A wall's horizontal extent: the 2nd and 98th percentiles of its voxels along
    ``cross(up, normal)``."""


@dataclass
class Structure:
    role: np.ndarray
    """(N,) uint8 role per surface voxel: ``NONE``, ``FLOOR``, ``WALL`` or ``CEILING``."""
    planes: list[Plane]
    tolerance_m: float
    """Half thickness of the planes."""

    def near(self, points: np.ndarray, normals: np.ndarray | None, role: int) -> np.ndarray:
        """(N,) bool: points within twice the tolerance of a plane of ``role`` whose normals
        (when given) agree with the plane's within 60 degrees (a vase's side next to the
        floor does not)."""
        out = np.zeros(len(points), bool)
        for p in self.planes:
            if p.role == role:
                on = np.abs(points @ p.normal - p.offset) <= 2 * self.tolerance_m
                out |= on if normals is None else on & (normals @ p.normal > np.cos(np.radians(60)))
        return out


def find_structure(
    points: np.ndarray,
    normals: np.ndarray,
    up: np.ndarray,
    *,
    voxel_size_m: float,
    camera_centre: np.ndarray | None = None,
    config: StructureConfig | None = None,
) -> Structure:
    """The structure planes and each surface voxel's role.

    Args:
        points: (N, 3) voxel centres in metres; normals: (N, 3) unit (zero rows allowed).
        up: (3,) unit vector against gravity.
        camera_centre: (3,) mean camera position, when known (bounds floor and ceiling).
    """
    cfg = config or StructureConfig()
    role = np.zeros(len(points), np.uint8)
    tol = max(cfg.level_tolerance_m, 1.0 * voxel_size_m)
    planes: list[Plane] = []
    if len(points) == 0:
        return Structure(role, planes, tol)
    h = points @ up
    cos_up = normals @ up
    cam_h = float(camera_centre @ up) if camera_centre is not None else None
    cell_area = voxel_size_m**2
    facing = np.cos(np.radians(cfg.horizontal_deg))

    up_facing = cos_up > facing
    limit = None if cam_h is None else cam_h - cfg.floor_below_cameras_m
    floor_h = _extreme_level(
        h[up_facing], cell_area, cfg.min_plane_area_m2, tol, lowest=True, limit=limit
    )
    if floor_h is not None:
        role[(np.abs(h - floor_h) <= tol) & (cos_up > np.cos(np.radians(50)))] = FLOOR
        planes.append(Plane(FLOOR, up, floor_h))
    down_facing = cos_up < -facing
    limit = None if cam_h is None else cam_h + cfg.floor_below_cameras_m
    ceil_h = _extreme_level(
        h[down_facing], cell_area, cfg.min_plane_area_m2, tol, lowest=False, limit=limit
    )
    if ceil_h is not None and (floor_h is None or ceil_h - floor_h > 1.8):
        role[(np.abs(h - ceil_h) <= tol) & (cos_up < -np.cos(np.radians(50)))] = CEILING
        planes.append(Plane(CEILING, -up, -ceil_h))
    planes += _walls(points, normals, up, h, role, tol, cell_area, cfg)
    return Structure(role, planes, tol)


def _extreme_level(heights, cell_area, min_area, tol, *, lowest: bool, limit: float | None):
    """The lowest (highest) height with at least ``min_area`` of surface within ``tol``."""
    if len(heights) == 0:
        return None
    if limit is not None:
        heights = heights[heights <= limit] if lowest else heights[heights >= limit]
        if len(heights) == 0:
            return None
    bins = np.floor(heights / tol).astype(np.int64)
    keys, counts = np.unique(bins, return_counts=True)
    # Area within +-1 bin of each level (a level straddles bin edges).
    window = counts.copy()
    for shift in (-1, 1):
        pos = np.searchsorted(keys, keys + shift)
        pos_c = np.clip(pos, 0, len(keys) - 1)
        window += np.where(keys[pos_c] == keys + shift, counts[pos_c], 0)
    dense = np.flatnonzero(window * cell_area >= min_area)
    if len(dense) == 0:
        return None
    # Among the dense bins at the extreme end, take the one holding the most area.
    edge = keys[dense[0]] if lowest else keys[dense[-1]]
    near = dense[np.abs(keys[dense] - edge) <= 2]
    best = near[np.argmax(window[near])]
    sel = np.abs(bins - keys[best]) <= 1
    return float(np.median(heights[sel]))


def _walls(points, normals, up, h, role, tol, cell_area, cfg: StructureConfig) -> list[Plane]:
    """Wall planes by a greedy Hough vote over vertical planes; marks their voxels in
    ``role`` (in place)."""
    planes: list[Plane] = []
    horiz = normals - np.outer(normals @ up, up)
    norm = np.linalg.norm(horiz, axis=1)
    vertical = (norm > np.cos(np.radians(cfg.vertical_deg))) & (role == NONE)
    if vertical.sum() * cell_area < cfg.min_wall_area_m2:
        return planes
    # A horizontal frame (e1, e2) perpendicular to up.
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    idx = np.flatnonzero(vertical)
    n2 = horiz[idx] / norm[idx, None]
    theta = np.arctan2(n2 @ e2, n2 @ e1)
    rho = np.einsum("ij,ij->i", points[idx], n2)
    ang_bin = np.radians(6.0)
    tb = np.floor((theta + np.pi) / ang_bin).astype(np.int64)
    rb = np.floor(rho / tol).astype(np.int64)
    free = np.ones(len(idx), bool)
    held: list[np.ndarray] = []  # each plane's voxels
    for _ in range(64):
        if free.sum() * cell_area < cfg.min_wall_area_m2:
            break
        keys, counts = np.unique(np.stack([tb[free], rb[free]], axis=1), axis=0, return_counts=True)
        t0, r0 = keys[np.argmax(counts)]
        # The plane: mean normal and offset of the peak's votes, then every vertical voxel on it.
        peak = free & (np.abs(tb - t0) <= 1) & (np.abs(rb - r0) <= 1)
        nrm = n2[peak].mean(0)
        nrm /= np.linalg.norm(nrm)
        off = float(np.median(rho[peak]))
        d = points[idx] @ nrm - off
        on = free & (np.abs(d) <= tol) & (n2 @ nrm > np.cos(np.radians(20)))
        free &= ~(on | peak)
        members = idx[on]
        if len(members) * cell_area < cfg.min_wall_area_m2:
            if peak.sum() * cell_area * 4 < cfg.min_wall_area_m2:
                break
            continue
        lo, hi = np.percentile(h[members], [2, 98])
        if hi - lo < cfg.min_wall_height_m:
            continue
        # Bounding: surface within the wall's horizontal extent lying behind its plane.
        tangent = np.cross(up, nrm)
        u = points @ tangent
        u_lo, u_hi = np.percentile(u[members], [2, 98])
        inside = (u > u_lo) & (u < u_hi) & (h > lo) & (h < hi)
        behind = inside & (points @ nrm - off < -max(0.1, 3 * tol))
        if hi - lo < cfg.tall_wall_m and behind.sum() > cfg.max_behind_fraction * len(members):
            continue
        role[members] = WALL
        planes.append(Plane(WALL, nrm, off, (float(u_lo), float(u_hi))))
        held.append(members)
    return _drop_fronts(planes, held, points, up, role, tol, cfg)


def _in_front(pts: np.ndarray, wall: Plane, up: np.ndarray, tol: float, cfg) -> bool:
    """Whether a vertical surface (its voxels ``pts``) stands in front of ``wall``, as
    furniture against it does (:attr:`StructureConfig.max_furniture_depth_m`): its voxels'
    signed distances to the wall's plane have a median beyond twice the tolerance (and no
    farther than the depth) and a 10th percentile beyond the tolerance (two fits of one
    slightly curved wall cross each other, and lie on both sides), and most of them fall
    within the wall's horizontal extent. Only planes of the wall's orientation are fronts;
    the caller checks that."""
    d = pts @ wall.normal - wall.offset
    med, p10 = np.median(d), np.percentile(d, 10)
    if not (2 * tol < med <= cfg.max_furniture_depth_m and p10 > tol) or wall.extent is None:
        return False
    u = pts @ np.cross(up, wall.normal)
    return bool(np.mean((u > wall.extent[0]) & (u < wall.extent[1])) >= 0.5)


def _parallel(a: np.ndarray, b: np.ndarray) -> bool:
    """Two walls' normals within 10 degrees (facing the same way)."""
    return bool(a @ b > np.cos(np.radians(10.0)))


def _drop_fronts(planes, held, points, up, role, tol, cfg: StructureConfig) -> list[Plane]:
    """The wall planes without those standing in front of another wall plane of their
    orientation (:func:`_in_front`); their voxels go back to ``NONE`` (in place): a room's
    walls are its outermost vertical planes."""
    front = [
        any(
            _in_front(points[ma], b, up, tol, cfg)
            for j, b in enumerate(planes)
            if j != i and _parallel(a.normal, b.normal)
        )
        for i, (a, ma) in enumerate(zip(planes, held, strict=True))
    ]
    for f, m in zip(front, held, strict=True):
        if f:
            role[m] = NONE
    return [p for p, f in zip(planes, front, strict=True) if not f]
