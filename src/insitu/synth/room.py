"""Room records: a box of floor, walls and ceiling holding objects, each with its pose.

World frame: metres, z up, the floor at z = 0, the room spanning x in [-Lx/2, Lx/2] and
y in [-Ly/2, Ly/2]. Instance ids: 0 no surface, 1 floor, 2 ceiling, 3-6 the walls (+x, -x,
+y, -y), objects from :data:`FIRST_OBJECT_ID` on.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from insitu.errors import NotFound
from insitu.synth.catalog import CLASS_IDS
from insitu.synth.layout import Footprint, footprint_of
from insitu.synth.primitives import Primitive, Rect, Vec3, rot_z

FIRST_OBJECT_ID = 10


@dataclass(frozen=True, eq=True)
class SceneObject:
    """One object (or room surface) with its parts in its own frame and its world pose."""

    instance_id: int
    class_name: str
    parts: tuple[Primitive, ...]
    """Primitives in the object frame (origin at the footprint centre of its bottom)."""
    position: Vec3 = (0.0, 0.0, 0.0)
    """World position of the object frame's origin, metres."""
    yaw_rad: float = 0.0
    """Rotation of the object frame about world +z."""
    support_id: int = 0
    """Instance id of the table it stands on; 0 = the floor (and for room surfaces)."""
    top: tuple[float, float, float] | None = None
    """Table top in the object frame: (height, half x, half y), metres; None if not a table."""

    @property
    def class_id(self) -> int:
        return CLASS_IDS[self.class_name]

    @functools.cached_property
    def world_parts(self) -> tuple[Primitive, ...]:
        """The parts placed in the world."""
        return tuple(p.placed(self.position, self.yaw_rad) for p in self.parts)

    def bounds(self) -> np.ndarray:
        """(2, 3) world axis-aligned bounds [min, max], metres."""
        b = np.stack([p.bounds() for p in self.world_parts])
        return np.stack([b[:, 0].min(0), b[:, 1].max(0)])

    def centroid(self) -> np.ndarray:
        """(3,) volume-weighted mean of the parts' centres (area-weighted for surfaces)."""
        parts = self.world_parts
        if isinstance(parts[0], Rect):
            w = np.array([p.face_areas().sum() for p in parts])
            c = np.stack([p.corners().mean(0) for p in parts])
        else:
            w = np.array([p.volume() for p in parts])
            c = np.array([p.center for p in parts])
        return (w[:, None] * c).sum(0) / w.sum()

    def footprint(self) -> Footprint:
        return footprint_of(self.parts, self.position, self.yaw_rad)

    def top_footprint(self) -> tuple[Footprint, float]:
        """(world footprint of the table top, its height z); only for tables."""
        h, hx, hy = self.top  # type: ignore[misc]
        return Footprint(
            (self.position[0], self.position[1]), (hx, hy), self.yaw_rad
        ), self.position[2] + h

    def moved(self, position: Vec3, yaw_rad: float, support_id: int) -> SceneObject:
        """The same object at a new pose (on a new support)."""
        return SceneObject(
            self.instance_id, self.class_name, self.parts, position, yaw_rad, support_id, self.top
        )

    def T_world_obj(self) -> np.ndarray:
        """(4, 4) object-to-world transform."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rot_z(self.yaw_rad), self.position
        return T


@dataclass(frozen=True)
class Room:
    """A procedural room: surfaces, objects, and the free walkway the camera follows."""

    size_m: Vec3
    """(Lx, Ly, height), metres."""
    structure: tuple[SceneObject, ...]
    """Floor, ceiling and walls."""
    objects: tuple[SceneObject, ...]
    """Furniture and items, in placement order (tables before what stands on them)."""
    walkway_m: tuple[float, float] = (1.0, 1.0)
    """Semi-axes (x, y) of the camera's path round the room centre, a superellipse
    ``|x/a|^4 + |y/b|^4 = 1`` (a rounded rectangle) whose surroundings are kept free."""
    seed: int | None = None
    """Seed the room was generated from (None for hand-built rooms)."""
    day2_seed: int | None = None
    """For a day-2 variant: the seed :func:`make_day2` derived it with."""

    def all_objects(self) -> tuple[SceneObject, ...]:
        return self.structure + self.objects

    def object(self, instance_id: int) -> SceneObject:
        for o in self.all_objects():
            if o.instance_id == instance_id:
                return o
        raise NotFound(f"no object with instance id {instance_id} in this room")


def yaw_delta_deg(a_rad: float, b_rad: float) -> float:
    """Signed rotation from yaw ``a`` to yaw ``b`` in degrees, in (-180, 180]."""
    d = math.degrees(b_rad - a_rad) % 360.0
    return d - 360.0 if d > 180.0 else d
