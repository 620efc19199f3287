"""Placing objects without overlap: 2D footprints on the floor or on a table top.

A footprint is the object's local xy bounding rectangle, rotated by the object's yaw. Objects
on the floor may not overlap each other (or a table's footprint), nor the walkway: a band
around the camera's path (a rounded rectangle), so that the camera never stands inside furniture.
Objects on a table must lie within its top and not overlap each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from insitu.synth.catalog import Template, footprint_half

WALKWAY_HALF_WIDTH_M = 0.35
"""Half width of the band around the camera path kept free of objects."""
WALKWAY_POWER = 4.0
"""Exponent of the superellipse ``|x/a|^p + |y/b|^p = 1`` the camera walks along."""
FLOOR_MARGIN_M = 0.05
TABLE_MARGIN_M = 0.02


@dataclass(frozen=True)
class Footprint:
    """A rotated rectangle on the ground plane: centre, half sizes (m), yaw (rad)."""

    center: tuple[float, float]
    half: tuple[float, float]
    yaw_rad: float

    def corners(self, grow: float = 0.0) -> np.ndarray:
        """(4, 2) corners of the rectangle grown by ``grow`` metres on every side."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        hx, hy = self.half[0] + grow, self.half[1] + grow
        local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        return local @ np.array([[c, s], [-s, c]]) + np.asarray(self.center)

    def grid(self, n: int = 5) -> np.ndarray:
        """(n*n, 2) points spread over the rectangle (corners included)."""
        a = np.linspace(-1, 1, n)
        local = np.stack(np.meshgrid(a * self.half[0], a * self.half[1]), -1).reshape(-1, 2)
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return local @ np.array([[c, s], [-s, c]]) + np.asarray(self.center)


def footprint_of(template_parts, position, yaw_rad: float) -> Footprint:
    """The world footprint of parts placed at ``position`` (x, y, ...) with ``yaw_rad``."""
    cx, cy, hx, hy = footprint_half(tuple(template_parts))
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return Footprint(
        (position[0] + c * cx - s * cy, position[1] + s * cx + c * cy), (hx, hy), yaw_rad
    )


def overlap(a: Footprint, b: Footprint, margin: float) -> bool:
    """True when the rectangles come closer than ``margin`` (separating-axis test)."""
    ca, cb = a.corners(margin / 2), b.corners(margin / 2)
    for fp in (a, b):
        for ang in (fp.yaw_rad, fp.yaw_rad + math.pi / 2):
            axis = np.array([math.cos(ang), math.sin(ang)])
            pa, pb = ca @ axis, cb @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def within(inner: Footprint, outer: Footprint, margin: float) -> bool:
    """True when ``inner`` lies inside ``outer`` shrunk by ``margin``."""
    c, s = math.cos(outer.yaw_rad), math.sin(outer.yaw_rad)
    q = (inner.corners() - np.asarray(outer.center)) @ np.array([[c, -s], [s, c]])
    return bool(np.all(np.abs(q) <= np.asarray(outer.half) - margin))


def walkway_radius(xy: np.ndarray, walkway: tuple[float, float]) -> np.ndarray:
    """(N,) superellipse radius of points (N, 2): 1 on the camera path, 0 at the centre."""
    a, b = walkway
    p = WALKWAY_POWER
    return (np.abs(xy[:, 0] / a) ** p + np.abs(xy[:, 1] / b) ** p) ** (1 / p)


def clear_of_walkway(fp: Footprint, walkway: tuple[float, float]) -> bool:
    """True when the footprint keeps :data:`WALKWAY_HALF_WIDTH_M` from the camera path.

    For a convex path round the origin, ``|rho - 1| * min(a, b)`` (rho = the path's radius
    function) never exceeds the true distance to the path, so the test is conservative.
    """
    a, b = walkway
    rho = walkway_radius(fp.grid(), walkway)
    same_side = bool(np.all(rho < 1) or np.all(rho > 1))
    return same_side and bool(np.all(np.abs(rho - 1) * min(a, b) >= WALKWAY_HALF_WIDTH_M))


def find_spot(
    template: Template,
    rng: np.random.Generator,
    *,
    room_size: tuple[float, float, float],
    walkway: tuple[float, float],
    floor: list[Footprint],
    support: tuple[Footprint, float] | None = None,
    siblings: list[Footprint] = (),  # type: ignore[assignment]
    tries: int = 200,
) -> tuple[tuple[float, float, float], float] | None:
    """A random free pose for ``template``, or ``None`` after ``tries`` attempts.

    Args:
        floor: footprints already on the floor (only checked when ``support`` is None).
        support: (table-top footprint, top height z) to stand on, or None for the floor.
        siblings: footprints already on that table.

    Returns:
        (position (x, y, z) of the object's origin, yaw in radians), or None.
    """
    Lx, Ly, _ = room_size
    for _ in range(tries):
        yaw = float(rng.uniform(0, 2 * math.pi))
        if support is None:
            xy = rng.uniform([-Lx / 2, -Ly / 2], [Lx / 2, Ly / 2])
            pos = (float(xy[0]), float(xy[1]), 0.0)
        else:
            top, z = support
            local = rng.uniform(-np.asarray(top.half), np.asarray(top.half))
            c, s = math.cos(top.yaw_rad), math.sin(top.yaw_rad)
            pos = (
                top.center[0] + c * local[0] - s * local[1],
                top.center[1] + s * local[0] + c * local[1],
                z,
            )
        fp = footprint_of(template.parts, pos, yaw)
        if support is None:
            room = Footprint((0.0, 0.0), (Lx / 2, Ly / 2), 0.0)
            ok = (
                within(fp, room, FLOOR_MARGIN_M)
                and clear_of_walkway(fp, walkway)
                and not any(overlap(fp, other, FLOOR_MARGIN_M) for other in floor)
            )
        else:
            ok = within(fp, support[0], TABLE_MARGIN_M) and not any(
                overlap(fp, other, TABLE_MARGIN_M) for other in siblings
            )
        if ok:
            return pos, yaw
    return None
