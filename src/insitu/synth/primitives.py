"""Analytic solid primitives: boxes, vertical cylinders, spheres, and rectangles for the room.

World frame of every synthetic room: metres, z up, floor at z = 0. Rotations are about the
vertical axis only (``yaw_rad``, counter-clockwise seen from above), which is all the rooms
need (furniture stands upright) and keeps every primitive exactly ray-castable.

Face numbering (used for per-face materials and texture coordinates):

- :class:`Box`: 0 +x, 1 -x, 2 +y, 3 -y, 4 +z (top), 5 -z (bottom), in the box's own frame.
  An object's "front" is its local +x, so face 0 carries screens, clock faces and covers.
- :class:`Cylinder`: 0 side, 1 top, 2 bottom.  :class:`Sphere` and :class:`Rect`: 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from insitu.synth.textures import Material

Vec3 = tuple[float, float, float]
PLAIN = Material()
"""The default material: plain light grey."""


def rot_z(yaw_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``yaw_rad`` about +z."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _placed_point(p: Vec3, position: Vec3, yaw_rad: float) -> Vec3:
    q = rot_z(yaw_rad) @ np.asarray(p, dtype=np.float64) + np.asarray(position, dtype=np.float64)
    return (float(q[0]), float(q[1]), float(q[2]))


@dataclass(frozen=True)
class _Solid:
    """Shared fields: a centre, a yaw, a material and optional per-face materials."""

    kind: ClassVar[str]
    n_faces: ClassVar[int]

    def material_of(self, face: int) -> Material:
        for f, m in self.face_materials:  # type: ignore[attr-defined]
            if f == face:
                return m
        return self.material  # type: ignore[attr-defined]

    def placed(self, position: Vec3, yaw_rad: float):
        """The same primitive after rotating by ``yaw_rad`` about z and translating."""
        return replace(
            self,
            center=_placed_point(self.center, position, yaw_rad),  # type: ignore[attr-defined]
            yaw_rad=self.yaw_rad + yaw_rad,  # type: ignore[attr-defined]
        )


@dataclass(frozen=True)
class Box(_Solid):
    """A box rotated about z. ``center`` and ``half_size`` in metres."""

    center: Vec3
    half_size: Vec3
    yaw_rad: float = 0.0
    material: Material = PLAIN
    face_materials: tuple[tuple[int, Material], ...] = ()
    kind: ClassVar[str] = "box"
    n_faces: ClassVar[int] = 6

    def bounds(self) -> np.ndarray:
        """(2, 3) world axis-aligned bounds [min, max]."""
        hx, hy, hz = self.half_size
        c, s = abs(math.cos(self.yaw_rad)), abs(math.sin(self.yaw_rad))
        ext = np.array([c * hx + s * hy, s * hx + c * hy, hz])
        return np.stack([np.asarray(self.center) - ext, np.asarray(self.center) + ext])

    def face_areas(self) -> np.ndarray:
        hx, hy, hz = self.half_size
        yz, xz, xy = 4 * hy * hz, 4 * hx * hz, 4 * hx * hy
        return np.array([yz, yz, xz, xz, xy, xy])

    def volume(self) -> float:
        return 8.0 * float(np.prod(self.half_size))


@dataclass(frozen=True)
class Cylinder(_Solid):
    """A vertical (z-axis) cylinder; ``center`` is at mid-height, sizes in metres."""

    center: Vec3
    radius: float
    half_height: float
    yaw_rad: float = 0.0
    material: Material = PLAIN
    face_materials: tuple[tuple[int, Material], ...] = ()
    kind: ClassVar[str] = "cylinder"
    n_faces: ClassVar[int] = 3

    def bounds(self) -> np.ndarray:
        ext = np.array([self.radius, self.radius, self.half_height])
        return np.stack([np.asarray(self.center) - ext, np.asarray(self.center) + ext])

    def face_areas(self) -> np.ndarray:
        cap = math.pi * self.radius**2
        return np.array([2 * math.pi * self.radius * 2 * self.half_height, cap, cap])

    def volume(self) -> float:
        return math.pi * self.radius**2 * 2 * self.half_height


@dataclass(frozen=True)
class Sphere(_Solid):
    """A sphere; ``yaw_rad`` only turns its texture."""

    center: Vec3
    radius: float
    yaw_rad: float = 0.0
    material: Material = PLAIN
    face_materials: tuple[tuple[int, Material], ...] = ()
    kind: ClassVar[str] = "sphere"
    n_faces: ClassVar[int] = 1

    def bounds(self) -> np.ndarray:
        return np.stack(
            [np.asarray(self.center) - self.radius, np.asarray(self.center) + self.radius]
        )

    def face_areas(self) -> np.ndarray:
        return np.array([4 * math.pi * self.radius**2])

    def volume(self) -> float:
        return 4.0 / 3.0 * math.pi * self.radius**3


@dataclass(frozen=True)
class Rect:
    """A one-sided rectangle (room floor, walls, ceiling; also handy in tests).

    ``origin`` is the corner at texture (u, v) = (0, 0); ``axis_u`` / ``axis_v`` span the
    rectangle (their lengths are its width and height, metres). Seen from the side its normal
    points to, u runs right and v runs down: ``normal = normalize(axis_v x axis_u)``. Behind
    it, for inside tests and distances, is solid (a wall is the boundary of the room).
    """

    origin: Vec3
    axis_u: Vec3
    axis_v: Vec3
    material: Material = PLAIN
    kind: ClassVar[str] = "rect"
    n_faces: ClassVar[int] = 1

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(np.asarray(self.axis_v), np.asarray(self.axis_u))
        return n / np.linalg.norm(n)

    def corners(self) -> np.ndarray:
        o, u, v = (np.asarray(a, dtype=np.float64) for a in (self.origin, self.axis_u, self.axis_v))
        return np.stack([o, o + u, o + u + v, o + v])

    def bounds(self) -> np.ndarray:
        c = self.corners()
        return np.stack([c.min(0), c.max(0)])

    def face_areas(self) -> np.ndarray:
        return np.array([float(np.linalg.norm(np.cross(self.axis_u, self.axis_v)))])

    def volume(self) -> float:
        return 0.0

    def material_of(self, face: int) -> Material:
        return self.material

    def placed(self, position: Vec3, yaw_rad: float) -> Rect:
        R = rot_z(yaw_rad)
        return replace(
            self,
            origin=_placed_point(self.origin, position, yaw_rad),
            axis_u=tuple(float(x) for x in R @ np.asarray(self.axis_u)),
            axis_v=tuple(float(x) for x in R @ np.asarray(self.axis_v)),
        )


Primitive = Box | Cylinder | Sphere | Rect


def yaw_symmetric(parts: tuple[Primitive, ...], tol_m: float = 1e-6) -> bool:
    """Whether parts in an object's own frame form a surface of revolution about its vertical
    axis (local z): every part a vertical cylinder or a sphere centred on it (a cup, a bowl, a
    bottle, a vase, a potted plant). Turning such an object in place leaves its surface where
    it was; only its texture turns."""
    return bool(parts) and all(
        isinstance(p, Cylinder | Sphere) and math.hypot(p.center[0], p.center[1]) <= tol_m
        for p in parts
    )


PRIMITIVE_TYPES: dict[str, type] = {t.kind: t for t in (Box, Cylinder, Sphere, Rect)}
"""Primitive classes by their ``kind`` (the tag used in ground_truth.json)."""
