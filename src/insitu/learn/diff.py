"""The diff between two versions of a space: remembered objects unchanged, moved or missing,
and new objects.

For every object the user remembered on the old version:

1. **Found?** The in-situ model classifies every object of the new version
   (:func:`insitu.learn.reid.identify`, with its open-set rule). New-version objects that
   take the remembered object's class are its candidates. Candidates within the object's
   *reach* of each other (half its old bounding-box diagonal, at least
   ``attach_gap_voxels``) form groups; the group holding the candidate closest to the
   training data (open-set distance; among candidates of at least ``min_new_voxels`` if
   any) is the object, its largest member the *anchor*, the others its fragments (a
   segmentation can cut an object differently on another day). Candidates of other groups
   are *look-alikes*: a second object the model takes for it. No candidate: *missing*.
   Unknown pieces also count as fragments when they are within reach, at most
   ``max_fragment_fraction`` of the object's old size, nearest to its training draws, and
   within ``sqrt(threshold * d_between)`` of them (halfway, on a log scale, between the
   open-set threshold and the distance that separates two different objects): thin parts
   such as legs carry features mixed with the floor's.
2. **Where?** The new version is registered to the old (:mod:`insitu.learn.register`), and
   the object's old voxels are compared with the found voxels in the old frame:
   ``surface_distance`` = the smaller of the two directed median nearest-voxel distances
   (the smaller one, so an object seen only partly on one day still matches itself). It
   is *unchanged* when ``surface_distance <= move threshold``, else *moved*. The threshold
   is ``max(move_threshold_voxels * voxel, 2 * registration residual)``: 2 voxels by
   default, because both scans quantise a surface to a voxel and fusion shifts it by up to
   about one, so smaller motions are not measurable; a poor registration raises it.
3. **How far?** For a moved object its rigid motion is estimated (trimmed ICP of the old
   voxels onto the found ones, from 12 turns about the floor normal); ``displacement_m``
   is where that motion takes the old centroid, minus the old centroid (old frame).

**New objects**: thing objects of the new version that the open-set rule rejects (unknown
to the model) or that are look-alikes, that are not fragments of a found object, of at
least ``min_new_voxels`` voxels (a graph of 30 draws from fewer distinct voxels is mostly
repeats: such pieces are below what the model resolves), and that pass the space check.

**Space check**: a new object takes space that was free before. An object most of whose
voxels (``max_old_surface_fraction``) lie within ``old_surface_voxels`` of surfaces the
old version still has (its surfaces minus those of remembered objects found missing or
moved) is not new: it was there, and the model does not recognise it because it was never
taught (non-personalised objects are one broad null class; the paper names telling them
from new objects as a limitation) or because its features changed with the views (a
view-dependent encoder, a segment cut differently). It needs the registration, and it
only filters what the model already calls unknown.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from insitu.errors import ConfigError
from insitu.learn.actions import Personalization
from insitu.learn.core import InsituModel
from insitu.learn.data import object_members
from insitu.learn.register import Registration, register_scenes, transform_points, trimmed_icp
from insitu.learn.reid import Identification, identify
from insitu.scene.scene import Scene

STATES = ("unchanged", "moved", "missing")


@dataclass(frozen=True)
class DiffConfig:
    """Thresholds of :func:`diff_versions` (see the module docstring for their reasons)."""

    move_threshold_voxels: float = 2.0
    """Surface distance above which a found object counts as moved, in voxels."""
    min_new_voxels: int = 15
    """Smallest object reported as new (half a 30-voxel graph)."""
    attach_gap_voxels: float = 2.0
    """Smallest reach for fragments of a found object, in voxels."""
    max_fragment_fraction: float = 0.5
    """An unknown piece is a fragment of a found object only if at most this fraction of
    the object's old size (a piece is smaller than the whole)."""
    old_surface_voxels: float = 1.5
    """A new-version voxel within this many voxels of an old surface lies on that surface."""
    max_old_surface_fraction: float = 0.5
    """An unknown object is new only if at most this fraction of it lies on old surfaces
    (a new object takes space that was free; see the module docstring)."""
    n_graphs: int = 16
    """Graphs drawn per object for classification."""
    threshold_scale: float = 1.0
    """Multiplies the model's open-set threshold (see :func:`insitu.learn.reid.identify`)."""
    seed: int = 0
    """Seeds the graph draws (and the registration's subsampling)."""


@dataclass
class ObjectDiff:
    """What happened to one remembered object.

    Attributes:
        key: its key in the old version; label / name: its identity and personal name.
        state: "unchanged", "moved" or "missing" (or "untrained": remembered after the
            model was trained, so it cannot be looked for).
        matched: key of the object found in the new version (None when missing).
        parts: further new-version keys found to be fragments of it.
        displacement_m: (3,) old-frame motion of its centroid (zeros unless moved).
        rotation_deg: angle of its estimated rotation (moved objects).
        surface_distance_m: see the module docstring (None when missing).
        centroid_old: (3,) old-frame centroid; centroid_new: (3,) found centroid in the old
            frame (None when missing).
        motion: (4, 4) estimated rigid motion in the old frame (identity unless moved).
        identification: the model's output for the matched object.
        occupied_fraction: for a missing object, the fraction of its old voxels that have a
            surface of the new version within ``old_surface_voxels``: high means something
            is still where it was that the model does not recognise (a different object,
            or the same one looking different).
    """

    key: str
    label: str
    name: str | None
    class_name: str
    state: str
    matched: str | None = None
    parts: list[str] = field(default_factory=list)
    displacement_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation_deg: float = 0.0
    surface_distance_m: float | None = None
    centroid_old: np.ndarray = field(default_factory=lambda: np.zeros(3))
    centroid_new: np.ndarray | None = None
    motion: np.ndarray = field(default_factory=lambda: np.eye(4))
    identification: Identification | None = None
    occupied_fraction: float | None = None

    def to_dict(self) -> dict:
        r = lambda a: None if a is None else [round(float(v), 5) for v in np.ravel(a)]  # noqa: E731
        return {
            "key": self.key,
            "label": self.label,
            "name": self.name,
            "class_name": self.class_name,
            "state": self.state,
            "matched": self.matched,
            "parts": list(self.parts),
            "displacement_m": r(self.displacement_m),
            "distance_m": round(float(np.linalg.norm(self.displacement_m)), 5),
            "rotation_deg": round(self.rotation_deg, 3),
            "surface_distance_m": None
            if self.surface_distance_m is None
            else round(self.surface_distance_m, 5),
            "centroid_old": r(self.centroid_old),
            "centroid_new": r(self.centroid_new),
            "motion": None if self.motion is None else np.round(self.motion, 6).tolist(),
            "occupied_fraction": None
            if self.occupied_fraction is None
            else round(self.occupied_fraction, 4),
            "identification": None
            if self.identification is None
            else self.identification.to_dict(),
        }


@dataclass
class NewObject:
    key: str
    class_name: str
    n_voxels: int
    centroid_m: np.ndarray
    """New-frame centroid."""
    resembles: str | None = None
    """For a look-alike, the label of the remembered object the model takes it for."""
    identification: Identification | None = None
    old_surface_fraction: float = 0.0
    """Fraction of its voxels lying on surfaces the old version already had."""

    def to_dict(self) -> dict:
        return {
            "key": self.key,
            "class_name": self.class_name,
            "n_voxels": self.n_voxels,
            "centroid_m": [round(float(v), 5) for v in self.centroid_m],
            "resembles": self.resembles,
            "old_surface_fraction": round(self.old_surface_fraction, 4),
            "identification": None
            if self.identification is None
            else self.identification.to_dict(),
        }


@dataclass
class Diff:
    """The diff of a new version against an old one (see the module docstring)."""

    objects: list[ObjectDiff]
    new: list[NewObject]
    registration: Registration
    move_threshold_m: float
    identifications: list[Identification] = field(default_factory=list)
    lookalikes: list[NewObject] = field(default_factory=list)
    """Objects (of at least ``min_new_voxels``) the model takes for a remembered object that
    was found elsewhere; those that pass the space check are in :attr:`new` too."""

    def by_state(self, state: str) -> list[ObjectDiff]:
        return [o for o in self.objects if o.state == state]

    def object(self, key: str) -> ObjectDiff:
        for o in self.objects:
            if o.key == key:
                return o
        raise KeyError(key)

    def counts(self) -> dict[str, int]:
        c = {s: len(self.by_state(s)) for s in STATES}
        c["new"] = len(self.new)
        return c

    def carry_forward(self) -> list[dict]:
        """Actions for the new version that keep the identities found: each found object's
        fragments merged into it, and the object remembered under its old label. Log them on
        the new version before fine-tuning there (otherwise the found objects would be
        drawn as null samples while their old labels are positives)."""
        out = []
        for o in self.objects:
            if o.matched is None:
                continue
            if o.parts:
                out.append({"action": "merge", "keys": [o.matched, *o.parts]})
            out.append({"action": "remember", "key": o.matched, "label": o.label})
        return out

    def to_dict(self) -> dict:
        return {
            "counts": self.counts(),
            "move_threshold_m": round(self.move_threshold_m, 5),
            "registration": self.registration.to_dict(),
            "objects": [o.to_dict() for o in self.objects],
            "new": [n.to_dict() for n in self.new],
            "lookalikes": [n.to_dict() for n in self.lookalikes],
        }


def diff_versions(
    old: Scene,
    new: Scene,
    model: InsituModel,
    personalization: Personalization,
    *,
    registration: Registration | None = None,
    config: DiffConfig | None = None,
) -> Diff:
    """Compare version ``new`` with version ``old`` for the objects remembered on ``old``.

    Args:
        old: the old version's scene, with the user's merges applied (as from
            :func:`insitu.learn.actions.replay`).
        new: the new version's scene.
        model: the space's in-situ model (trained on ``old`` or later).
        personalization: what was remembered on ``old``.
        registration: a known new -> old registration (computed when None).
        config: thresholds.

    Raises:
        ConfigError: the scenes' features do not match the model.
        NotFound: a remembered key is not in ``old``.
    """
    cfg = config or DiffConfig()
    model.check_scene(new)
    reg = registration or register_scenes(old, new, seed=cfg.seed)
    vs = old.voxel_size_m
    thr = max(cfg.move_threshold_voxels * vs, 2.0 * reg.residual_m)
    ids = identify(
        model, new, n_graphs=cfg.n_graphs, seed=cfg.seed, threshold_scale=cfg.threshold_scale
    )
    by_key = {i.key: i for i in ids}
    new_mem, old_mem = object_members(new), object_members(old)
    new_pts = {
        o.key: reg.apply(np.asarray(new.voxel_coords)[new_mem[o.object_id]] * new.voxel_size_m)
        for o in new.objects
        if not o.stuff
    }
    up = up_axis(old)
    rule = model.openset or {}
    tau = float(rule.get("threshold", 0.0)) * cfg.threshold_scale
    d_frag = math.sqrt(tau * float(rule.get("d_between", 0.0)))
    claimed: set[str] = set()
    lookalike_keys: set[str] = set()
    results: list[ObjectDiff] = []
    for key, t in personalization.tracked.items():
        o = old.object(key)
        old_pts = np.asarray(old.voxel_coords)[old_mem[o.object_id]] * vs
        od = ObjectDiff(key, t.label, t.name, o.class_name, "missing", centroid_old=old_pts.mean(0))
        results.append(od)
        entry = model.labels.get(t.label)
        if entry is None or not entry.active:
            od.state = "untrained"
            continue
        found = _find(o, entry.index, ids, new, new_pts, claimed, cfg, d_frag)
        if found is None:
            continue
        anchor, parts, others = found
        lookalike_keys.update(others)
        od.matched, od.parts, od.identification = anchor.key, parts, anchor
        claimed.update([anchor.key, *parts])
        _place(od, old_pts, np.concatenate([new_pts[k] for k in [anchor.key, *parts]]), thr, up, vs)
    _occupancy(results, old, old_mem, new, reg, cfg)
    # Surfaces the old version still has: all but those of remembered objects now gone.
    gone = [old.object(od.key).object_id for od in results if od.state in ("missing", "moved")]
    still = np.asarray(old.voxel_coords)[~np.isin(old.voxel_object, gone)] * vs
    on_old = cKDTree(still)
    look = {k: model.labels.entries[by_key[k].index].label for k in lookalike_keys - claimed}
    new_list = _new_objects(new, by_key, claimed, look, new_pts, on_old, cfg)
    lookalikes = [
        NewObject(o.key, o.class_name, o.n_voxels, np.array(o.centroid), look[o.key], by_key[o.key])
        for o in new.objects
        if o.key in look and o.n_voxels >= cfg.min_new_voxels
    ]
    return Diff(results, new_list, reg, thr, ids, lookalikes)


def _occupancy(results, old: Scene, old_mem, new: Scene, reg: Registration, cfg) -> None:
    missing = [od for od in results if od.state == "missing"]
    if not missing:
        return
    tree = cKDTree(reg.apply(np.asarray(new.voxel_coords) * new.voxel_size_m))
    r = cfg.old_surface_voxels * old.voxel_size_m
    for od in missing:
        pts = np.asarray(old.voxel_coords)[old_mem[old.object(od.key).object_id]] * old.voxel_size_m
        d, _ = tree.query(pts, k=1, distance_upper_bound=r)
        od.occupied_fraction = float(np.mean(np.isfinite(d)))


def _find(o, index: int, ids, new: Scene, new_pts: dict, claimed: set, cfg, d_frag: float):
    """(anchor, fragment keys, look-alike keys) of remembered object ``o`` (class
    ``index``) among the new version's objects, or None when none takes its class."""
    vs = new.voxel_size_m
    cands = [i for i in ids if i.index == index and i.key in new_pts]
    if not cands:
        return None
    reach = max(cfg.attach_gap_voxels * vs, 0.5 * float(np.linalg.norm(o.size_m)))
    size = {x.key: x.n_voxels for x in new.objects}
    groups = _clusters(cands, new_pts, reach)

    def best(group):  # its closest member to the training data (big ones preferred)
        big = [c for c in group if size[c.key] >= cfg.min_new_voxels] or group
        return min(c.distance for c in big)

    group = min(groups, key=best)
    anchor = max(group, key=lambda c: (size[c.key], -c.distance))
    parts = [c.key for c in group if c is not anchor]
    found = np.concatenate([new_pts[c.key] for c in group])
    parts += [
        i.key
        for i in ids
        if i.index < 0
        and i.key in new_pts
        and i.key not in claimed
        and i.nearest_index == index
        and i.distance <= d_frag
        and size[i.key] <= cfg.max_fragment_fraction * o.n_voxels
        and _gap(new_pts[i.key], found) <= reach
    ]
    others = [c.key for g in groups if g is not group for c in g]
    return anchor, parts, others


def _clusters(cands, pts: dict, reach: float) -> list[list]:
    """Single-linkage groups of candidates whose voxel sets come within ``reach``."""
    groups: list[list] = []
    for c in cands:
        touching = [g for g in groups if any(_gap(pts[c.key], pts[m.key]) <= reach for m in g)]
        merged = [c] + [m for g in touching for m in g]
        groups = [g for g in groups if not any(g is t for t in touching)] + [merged]
    return groups


def _place(od: ObjectDiff, old_pts, found, thr: float, up, vs: float) -> None:
    """Unchanged or moved (with the motion) from the old and the found voxels (old frame)."""
    od.centroid_new = found.mean(0)
    od.surface_distance_m = _surface_distance(old_pts, found)
    if od.surface_distance_m <= thr:
        od.state = "unchanged"
        return
    od.state = "moved"
    od.motion = object_motion(old_pts, found, up=up, voxel_size_m=vs)
    od.displacement_m = transform_points(od.motion, od.centroid_old[None])[0] - od.centroid_old
    R = od.motion[:3, :3]
    od.rotation_deg = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _gap(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between two point sets."""
    small, large = (a, b) if len(a) <= len(b) else (b, a)
    return float(cKDTree(large).query(small, k=1)[0].min())


def _surface_distance(a: np.ndarray, b: np.ndarray) -> float:
    """min(median d(a -> b), median d(b -> a)), nearest-neighbour distances."""
    da = cKDTree(b).query(a, k=1)[0]
    db = cKDTree(a).query(b, k=1)[0]
    return float(min(np.median(da), np.median(db)))


def _new_objects(new: Scene, by_key, claimed, look: dict, new_pts, on_old: cKDTree, cfg):
    """Unknown thing objects and look-alikes: big enough, mostly off the old surfaces."""
    out = []
    r = cfg.old_surface_voxels * new.voxel_size_m
    for o in new.objects:
        i = by_key.get(o.key)
        if o.stuff or i is None or o.key in claimed or o.n_voxels < cfg.min_new_voxels:
            continue
        if i.index >= 0 and o.key not in look:
            continue
        d, _ = on_old.query(new_pts[o.key], k=1, distance_upper_bound=r)
        frac = float(np.mean(np.isfinite(d)))
        if frac <= cfg.max_old_surface_fraction:
            c = np.array(o.centroid)
            out.append(NewObject(o.key, o.class_name, o.n_voxels, c, look.get(o.key), i, frac))
    return out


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
) -> np.ndarray:
    """(4, 4) rigid motion taking an object's old voxels onto its new ones (one frame).

    Tries ``turns`` rotations about ``up`` through the centroids, refines each by trimmed ICP
    (70 % of the pairs: the two scans see different parts) and keeps the best.
    """
    if len(old_pts) < 3 or len(new_pts) < 3:
        raise ConfigError("object_motion: need at least 3 points on each side")
    tree = cKDTree(new_pts)
    co, cn = old_pts.mean(0), new_pts.mean(0)
    best = None
    for k in range(turns):
        R = _axis_angle(up, 2 * np.pi * k / turns)
        T0 = np.eye(4)
        T0[:3, :3], T0[:3, 3] = R, cn - R @ co
        T, rms, _ = trimmed_icp(
            old_pts, tree, new_pts, T0, trim=0.7, iters=30, tol_m=0.01 * voxel_size_m,
            max_dist_m=np.inf,
        )  # fmt: skip
        if best is None or rms < best[1]:
            best = (T, rms)
    return best[0]


def _axis_angle(axis: np.ndarray, theta: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


@dataclass
class DiffView:
    """What a viewer draws for a diff on the new version's mesh.

    Attributes:
        vertex_colors: (V, 3) uint8 colours of the new mesh: unchanged, moved and new
            objects in :data:`COLORS`, everything else its own colour, faded.
        missing: per missing object, its last geometry in the *new* frame: ``key``,
            ``name``, ``vertices`` (n, 3) float32, ``faces`` (m, 3) int64, ``color``.
    """

    vertex_colors: np.ndarray
    missing: list[dict]


COLORS = {
    "unchanged": (40, 200, 90),
    "moved": (255, 160, 0),
    "new": (40, 120, 255),
    "missing": (230, 30, 30),
}
"""RGB per state (the paper draws missing objects as red contours)."""


def diff_colors(diff: Diff, old: Scene, new: Scene, *, fade: float = 0.5) -> DiffView:
    """Per-vertex colours of ``new``'s mesh for ``diff`` and the missing objects' geometry."""
    base = np.asarray(new.mesh.colors, dtype=np.float32)
    colors = base * (1 - fade) + 160.0 * fade
    vo = np.asarray(new.vertex_object)
    ids = {o.key: o.object_id for o in new.objects}
    for od in diff.objects:
        if od.state in ("unchanged", "moved") and od.matched:
            for k in [od.matched, *od.parts]:
                colors[vo == ids[k]] = COLORS[od.state]
    for n in diff.new:
        colors[vo == ids[n.key]] = COLORS["new"]
    missing = []
    for od in diff.by_state("missing"):
        m = old.object_mesh(od.key)
        missing.append(
            {
                "key": od.key,
                "name": od.name,
                "label": od.label,
                "vertices": diff.registration.inverse_apply(m.vertices).astype(np.float32),
                "faces": np.asarray(m.faces, dtype=np.int64),
                "color": COLORS["missing"],
            }
        )
    return DiffView(np.clip(colors, 0, 255).astype(np.uint8), missing)
