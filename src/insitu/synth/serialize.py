"""Rooms to and from plain JSON-able dicts (the ``ground_truth.json`` object records).

Each object record holds what an evaluator needs without this package (world-space
primitives, bounds, centroid, pose) and what rebuilds the exact :class:`Room` (its parts in
the object frame, with materials).
"""

from __future__ import annotations

import math

from insitu.errors import CaptureError
from insitu.synth.catalog import CLASS_IDS
from insitu.synth.primitives import PRIMITIVE_TYPES, Box, Cylinder, Primitive, Rect, Sphere
from insitu.synth.room import Room, SceneObject
from insitu.synth.textures import Material


def primitive_to_dict(p: Primitive, *, materials: bool = True) -> dict:
    """A primitive's kind and parameters (metres, radians)."""
    if isinstance(p, Rect):
        d = {
            "kind": p.kind,
            "origin": list(p.origin),
            "axis_u": list(p.axis_u),
            "axis_v": list(p.axis_v),
        }
    else:
        d = {"kind": p.kind, "center": list(p.center), "yaw_rad": p.yaw_rad}
        if isinstance(p, Box):
            d["half_size"] = list(p.half_size)
        elif isinstance(p, Cylinder):
            d |= {"radius": p.radius, "half_height": p.half_height}
        else:
            d["radius"] = p.radius
    if materials:
        d["material"] = p.material.to_dict()
        if not isinstance(p, Rect) and p.face_materials:
            d["face_materials"] = [[f, m.to_dict()] for f, m in p.face_materials]
    return d


def primitive_from_dict(d: dict) -> Primitive:
    kind = d.get("kind")
    if kind not in PRIMITIVE_TYPES:
        raise CaptureError(f"ground truth: unknown primitive kind {kind!r}")
    mat = Material.from_dict(d["material"]) if "material" in d else Material()
    if kind == "rect":
        return Rect(tuple(d["origin"]), tuple(d["axis_u"]), tuple(d["axis_v"]), mat)
    faces = tuple((int(f), Material.from_dict(m)) for f, m in d.get("face_materials", []))
    c, yaw = tuple(d["center"]), float(d["yaw_rad"])
    if kind == "box":
        return Box(c, tuple(d["half_size"]), yaw, mat, faces)
    if kind == "cylinder":
        return Cylinder(c, float(d["radius"]), float(d["half_height"]), yaw, mat, faces)
    return Sphere(c, float(d["radius"]), yaw, mat, faces)


def object_to_dict(o: SceneObject) -> dict:
    b = o.bounds()
    return {
        "instance_id": o.instance_id,
        "class_name": o.class_name,
        "class_id": o.class_id,
        "structure": o.class_name in ("floor", "wall", "ceiling"),
        "support_id": o.support_id,
        "position_m": list(o.position),
        "yaw_deg": math.degrees(o.yaw_rad),
        "R_world_obj": o.T_world_obj()[:3, :3].tolist(),
        "aabb_min_m": b[0].tolist(),
        "aabb_max_m": b[1].tolist(),
        "centroid_m": o.centroid().tolist(),
        "top": None if o.top is None else list(o.top),
        "primitives": [primitive_to_dict(p, materials=False) for p in o.world_parts],
        "parts": [primitive_to_dict(p) for p in o.parts],
        "yaw_rad": o.yaw_rad,
    }


def object_from_dict(d: dict) -> SceneObject:
    if d["class_name"] not in CLASS_IDS:
        raise CaptureError(f"ground truth: unknown class {d['class_name']!r}")
    return SceneObject(
        int(d["instance_id"]),
        d["class_name"],
        tuple(primitive_from_dict(p) for p in d["parts"]),
        tuple(d["position_m"]),
        float(d["yaw_rad"]),
        int(d["support_id"]),
        None if d["top"] is None else tuple(d["top"]),
    )


def room_to_dict(room: Room) -> dict:
    return {
        "size_m": list(room.size_m),
        "walkway_m": list(room.walkway_m),
        "seed": room.seed,
        "day2_seed": room.day2_seed,
        "structure": [object_to_dict(o) for o in room.structure],
        "objects": [object_to_dict(o) for o in room.objects],
    }


def room_from_dict(d: dict) -> Room:
    try:
        return Room(
            tuple(d["size_m"]),
            tuple(object_from_dict(o) for o in d["structure"]),
            tuple(object_from_dict(o) for o in d["objects"]),
            tuple(d["walkway_m"]),
            d["seed"],
            d["day2_seed"],
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise CaptureError(f"ground truth: malformed room record ({exc!r})") from None
