"""Ground-truth queries for evaluation: surface samples, point labels, and reading it back.

``sample_surface`` gives points spread uniformly over the exposed surface area (accuracy and
completeness of a reconstruction); ``label_points`` gives the instance that owns arbitrary
world points (per-instance voxel IoU).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from insitu.errors import CaptureError, ConfigError, ShapeError
from insitu.synth.day2 import ObjectChange
from insitu.synth.room import Room
from insitu.synth.sdf import sample_primitive, sdf
from insitu.synth.serialize import room_from_dict

CONTACT_EPS_M = 0.005
"""A sample counts as hidden by contact when this far off the surface lies inside a solid."""


def _labelled_parts(room: Room, structure: bool):
    objs = room.all_objects() if structure else room.objects
    return [(o.instance_id, p) for o in objs for p in o.world_parts]


def sample_surface(
    room: Room,
    n: int,
    rng: np.random.Generator,
    *,
    structure: bool = True,
    drop_contact: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniformly distributed over the room's surfaces, by area.

    Args:
        n: number of points.
        structure: include floor, walls and ceiling.
        drop_contact: leave out surface no camera can see because it touches a solid (a box's
            bottom on the floor, a leg's top under the table top, a sphere inside another);
            the points are then uniform over the remaining area.

    Returns:
        points (n, 3) float64 world metres and instance_ids (n,) int64.
    """
    if n < 0:
        raise ConfigError(f"n must be >= 0, got {n}")
    parts = _labelled_parts(room, structure)
    if not parts or n == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    areas = np.array([p.face_areas().sum() for _, p in parts])
    got_p, got_i, have = [], [], 0
    for _ in range(100):
        if have >= n:
            break
        batch = max(256, int((n - have) * 1.3))
        counts = rng.multinomial(batch, areas / areas.sum())
        pts, nrm, ids = [], [], []
        for (iid, prim), k in zip(parts, counts, strict=True):
            if k:
                p, nl = sample_primitive(prim, int(k), rng)
                pts.append(p)
                nrm.append(nl)
                ids.append(np.full(len(p), iid, dtype=np.int64))
        pts, nrm, ids = np.concatenate(pts), np.concatenate(nrm), np.concatenate(ids)
        if drop_contact:
            exposed = _min_sdf(room, pts + CONTACT_EPS_M * nrm, 0.0)[0] >= 0
            pts, ids = pts[exposed], ids[exposed]
        got_p.append(pts)
        got_i.append(ids)
        have += len(pts)
    if have < n:
        raise ConfigError("sample_surface: almost no surface is exposed (all in contact?)")
    pts, ids = np.concatenate(got_p), np.concatenate(got_i)
    keep = np.sort(rng.permutation(len(pts))[:n])
    return pts[keep], ids[keep]


def _min_sdf(room: Room, p: np.ndarray, pad: float) -> tuple[np.ndarray, np.ndarray]:
    """(N,) smallest signed distance to any primitive and (N,) its instance id.

    Each object is only evaluated for the points inside its bounds grown by ``pad`` (+ a
    margin); farther points keep the structure's distance, which is all that matters there.
    """
    best = np.full(len(p), np.inf)
    owner = np.zeros(len(p), dtype=np.int64)
    for obj in room.all_objects():
        if obj.class_name in ("floor", "wall", "ceiling"):
            idx = np.arange(len(p))
        else:
            lo, hi = obj.bounds()
            m = pad + 0.01
            idx = np.flatnonzero(np.all((p >= lo - m) & (p <= hi + m), axis=1))
        if not len(idx):
            continue
        d = np.min(np.stack([sdf(prim, p[idx]) for prim in obj.world_parts]), axis=0)
        closer = d < best[idx]
        best[idx[closer]] = d[closer]
        owner[idx[closer]] = obj.instance_id
    return best, owner


def label_points(room: Room, points: np.ndarray, *, max_dist_m: float = 0.05) -> np.ndarray:
    """Ground-truth instance id of world points (N, 3), metres.

    A point inside a solid belongs to that object (behind a wall or under the floor counts as
    inside it); otherwise to the nearest surface within ``max_dist_m``; otherwise 0.

    Returns:
        (N,) int64 instance ids.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"points: expected (N, 3), got {p.shape}")
    if not max_dist_m >= 0:
        raise ConfigError(f"max_dist_m must be >= 0, got {max_dist_m}")
    best, owner = _min_sdf(room, p, max_dist_m)
    return np.where(best <= max_dist_m, owner, 0)


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """What ``ground_truth.json`` holds, parsed."""

    room: Room
    changes: tuple[ObjectChange, ...] | None
    """Day-2 change records (None for a day-1 capture)."""
    classes: dict[int, str]
    """Class id -> class name."""
    T_world_cam_true: np.ndarray
    """(N, 4, 4) poses the frames were rendered from."""
    raw: dict
    """The whole parsed file."""


def load_ground_truth(path: str | Path) -> GroundTruth:
    """Read the ``ground_truth.json`` of a synthetic capture (the folder or the file).

    Raises:
        CaptureError: missing or malformed file.
    """
    path = Path(path)
    f = path / "ground_truth.json" if path.is_dir() else path
    if not f.is_file():
        raise CaptureError(f"{f}: file is missing (not a synthetic capture?)")
    try:
        raw = json.loads(f.read_text())
        changes = raw.get("changes")
        return GroundTruth(
            room=room_from_dict(raw["room"]),
            changes=None if changes is None else tuple(ObjectChange.from_dict(c) for c in changes),
            classes={int(c["id"]): c["name"] for c in raw["classes"]},
            T_world_cam_true=np.array(
                [fr["T_world_cam_true"] for fr in raw["frames"]], dtype=np.float64
            ).reshape(-1, 4, 4),
            raw=raw,
        )
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise CaptureError(f"{f}: malformed ground truth ({exc!r})") from None


def surface_distance(room: Room, points: np.ndarray, *, pad_m: float = 0.5) -> np.ndarray:
    """(N,) unsigned distance in metres from world points (N, 3) to the nearest GT surface.

    Exact for points within ``pad_m`` of an object's bounds (every point, for the floor,
    walls and ceiling); farther from every object it is the distance to the structure.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"points: expected (N, 3), got {p.shape}")
    return np.abs(_min_sdf(room, p, pad_m)[0])
