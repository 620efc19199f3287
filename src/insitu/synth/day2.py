"""The "day 2" variant of a room: some objects moved, some removed, some added, with truth.

Only objects that carry nothing (no other object stands on them) are moved or removed, so
what stands on a table never floats. A moved object keeps its instance id and parts and
gets a new pose: ``p_day2 = Rz(rotation) (p_day1 - position_day1) + position_day1 +
displacement`` for every point p of the object; a floor object stays on the floor, a table
item goes to a (possibly different) table. Added objects get new instance ids.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from insitu.errors import ConfigError
from insitu.synth.catalog import Template
from insitu.synth.generate import place_new
from insitu.synth.layout import find_spot
from insitu.synth.primitives import Vec3, yaw_symmetric
from insitu.synth.room import Room, SceneObject, yaw_delta_deg

STATES = ("unchanged", "moved", "removed", "added")
MIN_MOVE_M = 0.3
"""A move displaces the object by at least this much, or turns it by MIN_TURN_DEG (a turn counts
only for an object that is not symmetric about its vertical axis)."""
MIN_TURN_DEG = 30.0


@dataclass(frozen=True)
class ObjectChange:
    """What happened to one object between day 1 and day 2."""

    instance_id: int
    class_name: str
    state: str
    """One of :data:`STATES`."""
    displacement_m: Vec3 = (0.0, 0.0, 0.0)
    """For "moved": day-2 minus day-1 position of the object's origin, metres (world)."""
    rotation_deg: float = 0.0
    """For "moved": day-2 minus day-1 yaw about +z, degrees in (-180, 180]."""
    centroid_before: Vec3 | None = None
    """Day-1 centroid (None for "added"), metres."""
    centroid_after: Vec3 | None = None
    """Day-2 centroid (None for "removed"), metres."""

    def to_dict(self) -> dict:
        return {
            "instance_id": self.instance_id,
            "class_name": self.class_name,
            "state": self.state,
            "displacement_m": list(self.displacement_m),
            "rotation_deg": self.rotation_deg,
            "centroid_before": None if self.centroid_before is None else list(self.centroid_before),
            "centroid_after": None if self.centroid_after is None else list(self.centroid_after),
        }

    @staticmethod
    def from_dict(d: dict) -> ObjectChange:
        cb, ca = d["centroid_before"], d["centroid_after"]
        return ObjectChange(
            d["instance_id"],
            d["class_name"],
            d["state"],
            tuple(d["displacement_m"]),
            d["rotation_deg"],
            None if cb is None else tuple(cb),
            None if ca is None else tuple(ca),
        )


def make_day2(
    room: Room, seed: int, *, n_moved: int = 2, n_removed: int = 1, n_added: int = 1
) -> tuple[Room, tuple[ObjectChange, ...]]:
    """A later state of ``room`` and the change record of every object (sorted by id).

    Raises:
        ConfigError: negative counts, more moves and removals than movable objects, or no
            free place found for a moved or added object.
    """
    if min(n_moved, n_removed, n_added) < 0:
        raise ConfigError("n_moved, n_removed and n_added must be >= 0")
    rng = np.random.default_rng([seed, 2])
    carriers = {o.support_id for o in room.objects}
    leaves = [o for o in room.objects if o.instance_id not in carriers]
    if n_moved + n_removed > len(leaves):
        raise ConfigError(
            f"asked to move {n_moved} and remove {n_removed} objects, but only "
            f"{len(leaves)} objects can be moved or removed"
        )
    pick = rng.permutation(len(leaves))
    removed = {leaves[i].instance_id for i in pick[:n_removed]}
    objects = [o for o in room.objects if o.instance_id not in removed]
    moving: list[int] = []
    # In permutation order; an object with no free place far enough (a bowl on a crowded
    # table, which a turn cannot move) leaves its turn to the next one.
    for i in pick[n_removed:]:
        if len(moving) == n_moved:
            break
        oid = leaves[i].instance_id
        k = next(j for j, o in enumerate(objects) if o.instance_id == oid)
        moved = _relocate(objects[k], objects[:k] + objects[k + 1 :], room, rng)
        if moved is not None:
            objects[k] = moved
            moving.append(oid)
    if len(moving) < n_moved:
        raise ConfigError(f"found a free place for only {len(moving)} of {n_moved} moved objects")
    next_id = max([o.instance_id for o in room.all_objects()], default=0) + 1
    for _ in range(n_added):
        slot = "table" if rng.random() < 0.5 else "floor"
        new = place_new(slot, next_id, objects, rng, size_m=room.size_m, walkway=room.walkway_m)
        if new is None:
            raise ConfigError("no free place for an added object")
        objects.append(new)
        next_id += 1
    day2 = replace(room, objects=tuple(objects), day2_seed=seed)
    return day2, _changes(room, day2, removed, set(moving))


def _relocate(
    obj: SceneObject, others: list[SceneObject], room: Room, rng: np.random.Generator
) -> SceneObject | None:
    """``obj`` at a new pose, or None when 20 tries found no free place far enough."""
    tpl = Template(obj.class_name, obj.parts, obj.top)
    tables = [o for o in others if o.top is not None]
    # A bowl or a bottle turned in place has the surface it had: no scan can tell it moved, so
    # for such an object only a displacement is a move.
    turns = not yaw_symmetric(obj.parts)
    for _ in range(20):
        if obj.support_id == 0 or not tables:
            floor = [o.footprint() for o in others if o.support_id == 0]
            spot, support = (
                find_spot(tpl, rng, room_size=room.size_m, walkway=room.walkway_m, floor=floor),
                0,
            )
        else:
            table = tables[int(rng.integers(len(tables)))]
            sib = [o.footprint() for o in others if o.support_id == table.instance_id]
            spot = find_spot(
                tpl,
                rng,
                room_size=room.size_m,
                walkway=room.walkway_m,
                floor=[],
                support=table.top_footprint(),
                siblings=sib,
                tries=60,
            )
            support = table.instance_id
        if spot is None:
            continue
        (x, y, z), yaw = spot
        dist = math.dist((x, y, z), obj.position)
        turned = turns and abs(yaw_delta_deg(obj.yaw_rad, yaw)) >= MIN_TURN_DEG
        if dist >= MIN_MOVE_M or turned:
            return obj.moved((x, y, z), yaw, support)
    return None


def _changes(day1: Room, day2: Room, removed: set[int], moved: set[int]):
    after = {o.instance_id: o for o in day2.objects}
    out = []
    for o in day1.objects:
        c1 = _vec(o.centroid())
        if o.instance_id in removed:
            out.append(ObjectChange(o.instance_id, o.class_name, "removed", centroid_before=c1))
            continue
        n = after.pop(o.instance_id)
        if o.instance_id in moved:
            d = _vec(np.subtract(n.position, o.position))
            out.append(
                ObjectChange(
                    o.instance_id,
                    o.class_name,
                    "moved",
                    d,
                    yaw_delta_deg(o.yaw_rad, n.yaw_rad),
                    c1,
                    _vec(n.centroid()),
                )
            )
        else:
            out.append(
                ObjectChange(
                    o.instance_id, o.class_name, "unchanged", centroid_before=c1, centroid_after=c1
                )
            )
    for n in after.values():
        out.append(
            ObjectChange(n.instance_id, n.class_name, "added", centroid_after=_vec(n.centroid()))
        )
    return tuple(sorted(out, key=lambda c: c.instance_id))


def _vec(a) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))
