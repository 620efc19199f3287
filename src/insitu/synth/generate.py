"""Generating rooms: textured floor, walls and ceiling, then objects placed one by one.

Everything follows from the seed. Placement order: tables, floor objects, table items; a
slot that finds no free place falls back to another group so the object count holds.
"""

from __future__ import annotations

import numpy as np

from insitu.errors import ConfigError
from insitu.synth.catalog import (
    FLOOR_CLASSES,
    FLOOR_WEIGHTS,
    SUPPORT_CLASS,
    TABLE_CLASSES,
    TABLE_WEIGHTS,
    build,
)
from insitu.synth.layout import find_spot
from insitu.synth.primitives import Rect, Vec3
from insitu.synth.room import FIRST_OBJECT_ID, Room, SceneObject
from insitu.synth.textures import Material


def structure(size_m: Vec3, rng: np.random.Generator) -> tuple[SceneObject, ...]:
    """Floor (id 1), ceiling (2) and walls (3-6) of a room, with random textured materials."""
    Lx, Ly, H = size_m
    floor_mat = [
        Material("planks", (0.62, 0.45, 0.28), (0.42, 0.28, 0.15), 0.15, seed=3),
        Material("checker", (0.85, 0.85, 0.8), (0.25, 0.25, 0.3), 0.4),
        Material("image_tiled", (0.9, 0.85, 0.8), scale_m=0.8, image="gravel"),
    ]
    tint = tuple(float(c) for c in rng.uniform(0.6, 0.95, 3))
    wall_mat = [
        Material("noise", tint, tuple(0.8 * c for c in tint), 0.3, seed=5),
        Material("stripes", tint, tuple(0.75 * c for c in tint), 0.25),
        Material("image_tiled", tint, scale_m=1.0, image="brick"),
    ]
    fm, wm = int(rng.integers(3)), int(rng.integers(3))
    accent = int(rng.integers(4))
    out = [
        SceneObject(
            1,
            "floor",
            (Rect((-Lx / 2, Ly / 2, 0.0), (Lx, 0.0, 0.0), (0.0, -Ly, 0.0), floor_mat[fm]),),
        ),
        SceneObject(
            2,
            "ceiling",
            (
                Rect(
                    (-Lx / 2, -Ly / 2, H),
                    (Lx, 0.0, 0.0),
                    (0.0, Ly, 0.0),
                    Material("noise", (0.92, 0.92, 0.9), (0.8, 0.8, 0.78), 0.5, seed=9),
                ),
            ),
        ),
    ]
    for k, (n, half_depth, width) in enumerate(
        [((-1, 0), Lx / 2, Ly), ((1, 0), Lx / 2, Ly), ((0, -1), Ly / 2, Lx), ((0, 1), Ly / 2, Lx)]
    ):
        normal = np.array([n[0], n[1], 0.0])  # points into the room
        right = np.cross([0.0, 0.0, 1.0], normal)
        origin = -normal * half_depth - right * width / 2 + np.array([0.0, 0.0, H])
        mat = wall_mat[(wm + 2) % 3] if k == accent else wall_mat[wm]
        rect = Rect(
            tuple(float(x) for x in origin),
            tuple(float(x) for x in right * width),
            (0.0, 0.0, -H),
            mat,
        )
        out.append(SceneObject(3 + k, "wall", (rect,)))
    return tuple(out)


def make_room(seed: int, *, n_objects: int = 12, size_m: Vec3 | None = None) -> Room:
    """A random room with ``n_objects`` objects: tables, things on them, things on the floor.

    Args:
        seed: everything (size, materials, classes, placement) follows from it.
        n_objects: 0 to 40 objects (about 1 table per 9 objects, up to 3; half the rest on
            tables, fewer where tables or table tops are full).
        size_m: (Lx, Ly, height) in metres; default random in [5, 7] x [4.5, 6] x [2.5, 2.8].

    Raises:
        ConfigError: bad arguments, or the objects do not fit in the room.
    """
    if not 0 <= n_objects <= 40:
        raise ConfigError(f"n_objects must be in [0, 40], got {n_objects}")
    rng = np.random.default_rng(seed)
    if size_m is None:
        size_m = tuple(float(x) for x in rng.uniform([5.0, 4.5, 2.5], [7.0, 6.0, 2.8]))
    if len(size_m) != 3 or min(size_m[:2]) < 3.0 or size_m[2] < 2.2:
        raise ConfigError(f"size_m must be (Lx, Ly, H) with Lx, Ly >= 3 and H >= 2.2, got {size_m}")
    size_m = tuple(float(x) for x in size_m)
    walkway = (max(0.6, size_m[0] / 2 - 1.0), max(0.6, size_m[1] / 2 - 1.0))
    n_tables = 0 if n_objects < 3 else min(3, max(1, round(n_objects / 9)))
    n_on_tables = (n_objects - n_tables) // 2 if n_tables else 0
    plan = (
        [SUPPORT_CLASS] * n_tables
        + ["floor"] * (n_objects - n_tables - n_on_tables)
        + ["table"] * n_on_tables
    )
    objects: list[SceneObject] = []
    for slot in plan:
        obj = place_new(
            slot, FIRST_OBJECT_ID + len(objects), objects, rng, size_m=size_m, walkway=walkway
        )
        if obj is None:
            raise ConfigError(f"could not fit {n_objects} objects in a room of {size_m} m")
        objects.append(obj)
    return Room(size_m, structure(size_m, rng), tuple(objects), walkway, seed)


def place_new(
    slot: str,
    instance_id: int,
    objects: list[SceneObject],
    rng: np.random.Generator,
    *,
    size_m: Vec3,
    walkway: tuple[float, float],
) -> SceneObject | None:
    """Build and place one new object of group ``slot`` ("dining table", "floor", "table").

    A group that finds no free place falls back to another (table item to floor, floor to
    table item, table to floor), so the room gets its object count. None if nothing fits.
    """
    groups = {
        "table": ["table"] * 6 + ["floor"] * 6,
        "floor": ["floor"] * 8 + ["table"] * 4,
        SUPPORT_CLASS: [SUPPORT_CLASS] * 4 + ["floor"] * 8,
    }
    for group in groups[slot]:
        if group == "table":
            tables = [o for o in objects if o.top is not None]
            if not tables:
                continue
            table = tables[int(rng.integers(len(tables)))]
            name = _weighted(rng, TABLE_CLASSES, TABLE_WEIGHTS)
            tpl = build(name, rng, on_table=True)
            sib = [o.footprint() for o in objects if o.support_id == table.instance_id]
            spot = find_spot(
                tpl,
                rng,
                room_size=size_m,
                walkway=walkway,
                floor=[],
                support=table.top_footprint(),
                siblings=sib,
                tries=60,
            )
            support = table.instance_id
        else:
            name = group if group == SUPPORT_CLASS else _weighted(rng, FLOOR_CLASSES, FLOOR_WEIGHTS)
            tpl = build(name, rng)
            floor = [o.footprint() for o in objects if o.support_id == 0]
            spot = find_spot(tpl, rng, room_size=size_m, walkway=walkway, floor=floor)
            support = 0
        if spot is not None:
            return SceneObject(instance_id, name, tpl.parts, spot[0], spot[1], support, tpl.top)
    return None


def _weighted(rng: np.random.Generator, names: tuple[str, ...], weights: tuple[int, ...]) -> str:
    p = np.asarray(weights, dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]
