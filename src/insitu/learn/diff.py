"""The diff between two versions of a space: remembered objects unchanged, moved or missing,
and new objects.

For the objects the user remembered on the old version (each with a trained class):

1. **Evidence.** The new version is registered to the old (:mod:`insitu.learn.register`).
   For every pair (remembered object, thing object of the new version) four distances are
   weighed (:mod:`insitu.learn.evidence`): the in-situ model's (the new object's embedding
   against the remembered object's training draws), the fused features', the colours' and
   the extents', each scaled by how different two different objects of the old version
   are by that cue, and averaged (``combined``: 0 = identical, 1 = as different as two
   objects of this room usually are). A weak encoder thus does not decide alone, and the
   thresholds below hold for any encoder: the scales are read off the scan.
2. **Where it was.** A new object is *in place* for a remembered one when at least
   ``in_place_fraction`` of its voxels lie on the remembered object's old surface or
   it covers that fraction of it (both within ``surface_voxels``, old frame).
3. **Matching.** Remembered and new objects are paired one to one (Hungarian, scipy's
   ``linear_sum_assignment``) on the combined distance divided by its bar: ``match_in_place``
   for an in-place pair (an object where it was needs little more to be itself),
   ``match_elsewhere`` otherwise (it must look like itself). Pairs over their bar are not
   matched; a remembered object without a match is *missing*.
4. **Fragments.** Other unmatched new objects that lie mostly (``in_place_fraction``) on
   the matched object's surface, as the remembered object would be after its estimated
   motion, are its fragments (a segmentation can cut an object differently on another day).
5. **Unchanged or moved.** The remembered object's old voxels are compared with the found
   voxels in the old frame: ``surface_distance`` = the smaller of the two directed median
   nearest-voxel distances (the smaller one, so an object seen only partly on one day still
   matches itself). It is *unchanged* when ``surface_distance <= move threshold``, else
   *moved*. The threshold is ``max(move_threshold_voxels * voxel, 2 * registration
   residual)``: both scans quantise a surface to a voxel and fusion shifts it by up to
   about one, so smaller motions are not measurable; a poor registration raises it. A moved
   object's rigid motion is estimated (trimmed ICP of the old voxels onto the found ones,
   from 12 turns about the floor normal); ``displacement_m`` is where that motion takes the
   old centroid, minus the old centroid (old frame).

**New objects**: unmatched thing objects of the new version, not fragments, of at least
``min_new_voxels`` voxels (a graph of 30 draws from fewer distinct voxels is mostly
repeats), that pass the space check: a new object takes space that was free before. An
object most of whose voxels (``max_old_surface_fraction``) lie within ``surface_voxels``
of surfaces the old version still has (its surfaces minus those of remembered objects
found missing or moved) is not new: it was there, never taught (non-personalised objects
are one broad null class; the paper names telling them from new objects as a limitation),
or cut differently. **Look-alikes** are unmatched objects the model classifies as a
remembered object that was found elsewhere or is missing; they are reported separately.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from insitu.errors import ConfigError
from insitu.learn.actions import Personalization
from insitu.learn.core import InsituModel
from insitu.learn.data import object_members
from insitu.learn.evidence import (
    ObjectShape,
    describe,
    evidence_scales,
    gather_evidence,
    merged_shape,
)
from insitu.learn.register import Registration, register_scenes, transform_points, trimmed_icp
from insitu.learn.reid import Identification, between_object_distance, identify_with_distances
from insitu.scene.geometry import voxel_edges
from insitu.scene.scene import Scene

STATES = ("unchanged", "moved", "missing")


@dataclass(frozen=True)
class DiffConfig:
    """Thresholds of :func:`diff_versions` (see the module docstring for their reasons)."""

    move_threshold_voxels: float = 2.0
    """Surface distance above which a found object counts as moved, in voxels."""
    min_new_voxels: int = 15
    """Smallest object reported as new (half a 30-voxel graph)."""
    surface_voxels: float = 1.5
    """A voxel within this many voxels of a surface lies on that surface."""
    in_place_fraction: float = 0.5
    """Share of a new object on a remembered object's old surface (or of the remembered
    object covered by it) that makes the pair in place; also what makes a fragment."""
    match_in_place: float = 0.5
    """Largest combined distance of an in-place pair that is still the same object."""
    match_elsewhere: float = 0.33
    """Largest combined distance of a pair that is not in place (a moved object).

    Both bars are calibrated on eight synthetic day-1 / day-2 rooms (four with the oracle
    encoder, four with ``bridge:lite0``; ``benchmarks/insitu_learning.py``): the same
    object where it was came within 0.39, anything else in its place no closer than 0.60;
    a moved object within 0.26 of itself, the nearest object to a missing one no closer
    than 0.41. The distances are scaled by the scan's own object differences (see
    :mod:`insitu.learn.evidence`), so the bars do not depend on the encoder."""
    max_old_surface_fraction: float = 0.5
    """An unmatched object is new only if at most this fraction of it lies on old surfaces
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
        evidence: the scaled cue distances of the match (see :mod:`insitu.learn.evidence`).
        in_place: the match was found where the object was (see the module docstring).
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
    evidence: dict | None = None
    in_place: bool = False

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
            "evidence": self.evidence,
            "in_place": self.in_place,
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
    parts: list[str] = field(default_factory=list)
    """Further new-version keys adjacent to it, reported with it as one new object."""

    def to_dict(self) -> dict:
        return {
            "key": self.key,
            "parts": list(self.parts),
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
    """The model's output for every thing object of the new version."""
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

    def carry_forward(
        self, taught: Personalization | None = None, *, base: str | None = None
    ) -> list[dict]:
        """Actions for the new version that keep what the user taught, for every remembered
        object found there: its fragments merged into it, the object remembered under its
        old label, and its personal name. Each action says where it comes from
        (``"carried_from": {"version": base, "key": old key}``). Logged on the new version,
        they also let fine-tuning there draw the found objects as their labels, not as null
        samples.

        Args:
            taught: what the user already did on the new version: objects tracked there
                already, and labels tracked there already, are left as the user set them.
            base: the old version's name, recorded in each action.
        """
        taught = taught or Personalization()
        labels_there = {t.label for t in taught.tracked.values()}
        out = []
        for o in self.objects:
            if o.matched is None or o.matched in taught.tracked or o.label in labels_there:
                continue
            src = {"carried_from": {"version": base, "key": o.key}}
            if o.parts:
                out.append({"action": "merge", "keys": [o.matched, *o.parts], **src})
            out.append({"action": "remember", "key": o.matched, "label": o.label, **src})
            if o.name:
                out.append({"action": "rename", "key": o.matched, "name": o.name, **src})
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
    things = [o.key for o in new.objects if not o.stuff]  # walls and floors are not candidates
    ids, class_dist = identify_with_distances(
        model,
        new,
        keys=things,
        n_graphs=cfg.n_graphs,
        seed=cfg.seed,
        threshold_scale=cfg.threshold_scale,
    )
    by_key = {i.key: i for i in ids}
    row_of = {i.key: r for r, i in enumerate(ids)}
    new_mem, old_mem = object_members(new), object_members(old)
    new_pts = {
        k: reg.apply(
            np.asarray(new.voxel_coords)[new_mem[new.object(k).object_id]] * new.voxel_size_m
        )
        for k in things
    }
    results: list[ObjectDiff] = []
    trained: list[tuple[ObjectDiff, int]] = []  # (result, class index)
    for key, t in personalization.tracked.items():
        o = old.object(key)
        pts = np.asarray(old.voxel_coords)[old_mem[o.object_id]] * vs
        od = ObjectDiff(key, t.label, t.name, o.class_name, "missing", centroid_old=pts.mean(0))
        results.append(od)
        entry = model.labels.get(t.label)
        if entry is None or not entry.active:
            od.state = "untrained"
        else:
            trained.append((od, entry.index))
    old_shapes = describe(old, old_mem, [od.key for od, _ in trained])
    new_shapes = [
        dataclasses.replace(x, points=new_pts[x.key]) for x in describe(new, new_mem, things)
    ]
    claimed: set[str] = set()
    r = cfg.surface_voxels * vs
    adjacency = object_adjacency(new, things)
    if trained and new_shapes:
        refs = describe(
            old,
            old_mem,
            [o.key for o in old.objects if not o.stuff and o.key not in personalization.tracked],
        )
        model_d = np.stack([class_dist[[row_of[k] for k in things], c] for _, c in trained])
        matcher = _Matcher(
            old_shapes,
            new_shapes,
            refs,
            model_d,
            between_object_distance(model),
            adjacency,
            r,
            cfg,
        )
        found = [od for od, _ in trained]
        matcher.match_singles(found, claimed)
        matcher.grow(found, claimed)
        matcher.match_unions(found, claimed)
        up = up_axis(old)
        for i, (od, _) in enumerate(trained):
            if od.matched is not None:
                _settle(od, old_shapes[i].points, new_pts, things, claimed, thr, up, vs, cfg)
    _occupancy(results, old, old_mem, new, reg, cfg)
    # Surfaces the old version still has: all but those of remembered objects now gone.
    gone = [old.object(od.key).object_id for od in results if od.state in ("missing", "moved")]
    still = np.asarray(old.voxel_coords)[~np.isin(old.voxel_object, gone)] * vs
    on_old = cKDTree(still)
    labels_of = {e.index: e.label for e in model.labels.entries}
    tracked_index = {c for _, c in trained}
    look = {
        k: labels_of[by_key[k].index]
        for k in things
        if k not in claimed and by_key[k].index in tracked_index
    }
    new_list = _new_objects(new, by_key, claimed, look, new_pts, on_old, adjacency, cfg)
    lookalikes = [
        NewObject(o.key, o.class_name, o.n_voxels, np.array(o.centroid), look[o.key], by_key[o.key])
        for o in new.objects
        if o.key in look and o.n_voxels >= cfg.min_new_voxels
    ]
    return Diff(results, new_list, reg, thr, ids, lookalikes)


class _Matcher:
    """Pairs remembered objects (old) with thing objects of the new version (see the module
    docstring, steps 1, 3 and 4), writing ``matched``, ``parts``, ``evidence`` and
    ``in_place`` into the :class:`ObjectDiff` of each remembered object it finds.

    The cue scales are computed once, from all remembered objects, so every comparison
    (single objects, grown matches, unions) is on one scale."""

    def __init__(
        self, old, new, refs, model_d, model_scale: float, adjacency, r: float, cfg: DiffConfig
    ):
        self.old, self.new, self.model_d = old, new, model_d
        self.adjacency, self.r, self.cfg = adjacency, r, cfg
        self.scales = evidence_scales(old, refs, model_scale)
        self.col = {x.key: j for j, x in enumerate(new)}

    def evidence(self, rows: list[int], groups: list[list[str]], *, place: bool = True):
        """Evidence between old objects ``rows`` and new candidates, each the union of
        ``groups`` of new keys (the model's distance: the pieces' voxel-weighted mean), and
        which pairs are in place (None without ``place``)."""
        parts = [[self.new[self.col[k]] for k in g] for g in groups]
        shapes = [merged_shape(p, p[0].key) if len(p) > 1 else p[0] for p in parts]
        md = np.array(
            [
                [
                    np.average(
                        self.model_d[i, [self.col[x.key] for x in p]],
                        weights=[x.n_voxels for x in p],
                    )
                    for p in parts
                ]
                for i in rows
            ]
        )
        olds = [self.old[i] for i in rows]
        ev = gather_evidence(olds, shapes, [], md, 0.0, scales=self.scales)
        if not place:
            return ev, None
        return ev, _in_place(olds, shapes, self.r, self.cfg.in_place_fraction)

    def _take(self, results, rows, groups, claimed: set[str]) -> None:
        ev, in_place = self.evidence(rows, groups)
        for a, b in _assign(ev.combined, in_place, self.cfg):
            od = results[rows[a]]
            od.matched, od.parts = groups[b][0], list(groups[b][1:])
            od.in_place, od.evidence = bool(in_place[a, b]), ev.explain(a, b)
            claimed.update(groups[b])

    def match_singles(self, results: list[ObjectDiff], claimed: set[str]) -> None:
        """One-to-one pairs of remembered objects and single new objects."""
        self._take(results, list(range(len(results))), [[x.key] for x in self.new], claimed)

    def grow(self, results: list[ObjectDiff], claimed: set[str]) -> None:
        """Each match takes the adjacent unmatched pieces that bring it closer to the
        remembered object, one at a time (an object cut into pieces on the new version)."""
        for i, od in enumerate(results):
            if od.matched is None:
                continue
            while True:
                mine = [od.matched, *od.parts]
                trials = sorted({m for k in mine for m in self.adjacency[k]} - claimed)
                if not trials:
                    break
                ev, _ = self.evidence([i], [[*mine, k] for k in trials], place=False)
                j = int(np.argmin(ev.combined[0]))
                if float(ev.combined[0, j]) > od.evidence["combined"]:
                    break
                od.parts.append(trials[j])
                od.evidence = ev.explain(0, j)
                claimed.add(trials[j])

    def match_unions(self, results: list[ObjectDiff], claimed: set[str]) -> None:
        """Remembered objects still unmatched against unions of adjacent unmatched pieces."""
        rows = [i for i, od in enumerate(results) if od.matched is None]
        size = {x.key: x.n_voxels for x in self.new}
        free = [x.key for x in self.new if x.key not in claimed]
        groups = [g for g in _adjacent_groups(self.adjacency, free, size) if len(g) > 1]
        if rows and groups:
            self._take(results, rows, groups, claimed)


def _settle(od: ObjectDiff, old_pts, new_pts: dict, things, claimed: set[str], thr, up, vs, cfg):
    """Unchanged or moved; then the unmatched pieces lying on the surface the object has
    now (its old voxels after its motion) join it as fragments, and it is placed again."""
    r = cfg.surface_voxels * vs
    _place(od, old_pts, np.concatenate([new_pts[k] for k in [od.matched, *od.parts]]), thr, up, vs)
    tree = cKDTree(transform_points(od.motion, old_pts))
    pieces = []
    for k in things:
        if k not in claimed:
            d, _ = tree.query(new_pts[k], k=1, distance_upper_bound=r)
            if np.mean(np.isfinite(d)) >= cfg.in_place_fraction:
                pieces.append(k)
    if pieces:
        od.parts += pieces
        claimed.update(pieces)
        found = np.concatenate([new_pts[k] for k in [od.matched, *od.parts]])
        _place(od, old_pts, found, thr, up, vs)


def _in_place(old: list[ObjectShape], new: list[ObjectShape], r: float, frac: float) -> np.ndarray:
    """(n_old, n_new) bool: the old object's surface is mostly seen again as things, and the
    new object lies on it or covers it (a small piece on the spot of an object that moved
    away is not in place)."""
    out = np.zeros((len(old), len(new)), dtype=bool)
    if not old or not new:
        return out
    pts = np.concatenate([x.points for x in new])
    owner = np.repeat(np.arange(len(new)), [x.n_voxels for x in new])
    tree = cKDTree(pts)
    sizes = np.array([x.n_voxels for x in new], dtype=np.float64)
    for i, o in enumerate(old):
        d, j = tree.query(o.points, k=1, distance_upper_bound=r)
        hit = np.isfinite(d)
        if hit.mean() < frac:
            continue
        covered = np.bincount(owner[j[hit]], minlength=len(new)) / max(o.n_voxels, 1)
        near = cKDTree(o.points).query_ball_point(pts, r, return_length=True) > 0
        on = np.bincount(owner[near], minlength=len(new)) / sizes
        out[i] = (covered >= frac) | (on >= frac)
    return out


def _assign(combined: np.ndarray, in_place: np.ndarray, cfg: DiffConfig) -> list[tuple[int, int]]:
    """One-to-one pairs (old row, new column) of least total scaled distance, each within its
    bar (``match_in_place`` or ``match_elsewhere``)."""
    if combined.size == 0:
        return []
    cost = combined / np.where(in_place, cfg.match_in_place, cfg.match_elsewhere)
    cost = np.where(np.isfinite(cost), cost, 1e6)
    rows, cols = linear_sum_assignment(cost)
    return [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if cost[i, j] <= 1.0]


def object_adjacency(scene: Scene, keys: list[str]) -> dict[str, set[str]]:
    """For each object of ``keys``, the others of ``keys`` one of whose voxels is
    26-adjacent to one of its voxels (computed once: matching asks it many times)."""
    out: dict[str, set[str]] = {k: set() for k in keys}
    if not keys:
        return out
    ids = np.array([scene.object(k).object_id for k in keys])
    vo = np.asarray(scene.voxel_object)
    rows = np.flatnonzero(np.isin(vo, ids))
    key_of = {int(i): k for i, k in zip(ids, keys, strict=True)}
    e = voxel_edges(np.asarray(scene.voxel_coords)[rows])
    a, b = vo[rows[e[:, 0]]], vo[rows[e[:, 1]]]
    for x, y in {(int(x), int(y)) for x, y in zip(a, b, strict=True) if x != y}:
        out[key_of[x]].add(key_of[y])
        out[key_of[y]].add(key_of[x])
    return out


def _adjacent_groups(adjacency: dict[str, set[str]], keys, size: dict[str, int]) -> list[list[str]]:
    """The objects ``keys`` grouped by adjacency among themselves (connected components),
    each group largest object first."""
    keys = list(keys)
    col = {k: n for n, k in enumerate(keys)}
    a = [col[k] for k in keys for m in adjacency.get(k, ()) if m in col]
    b = [col[m] for k in keys for m in adjacency.get(k, ()) if m in col]
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(keys),) * 2)
    n, label = connected_components(graph, directed=False)
    groups = [[keys[m] for m in np.flatnonzero(label == c)] for c in range(n)]
    return [sorted(g, key=lambda k: -size[k]) for g in groups]


def _occupancy(results, old: Scene, old_mem, new: Scene, reg: Registration, cfg) -> None:
    missing = [od for od in results if od.state == "missing"]
    if not missing:
        return
    tree = cKDTree(reg.apply(np.asarray(new.voxel_coords) * new.voxel_size_m))
    r = cfg.surface_voxels * old.voxel_size_m
    for od in missing:
        pts = np.asarray(old.voxel_coords)[old_mem[old.object(od.key).object_id]] * old.voxel_size_m
        d, _ = tree.query(pts, k=1, distance_upper_bound=r)
        od.occupied_fraction = float(np.mean(np.isfinite(d)))


def _place(od: ObjectDiff, old_pts, found, thr: float, up, vs: float) -> None:
    """Unchanged or moved (with the motion) from the old and the found voxels (old frame)."""
    od.centroid_new = found.mean(0)
    od.surface_distance_m = _surface_distance(old_pts, found)
    if od.surface_distance_m <= thr:
        od.state = "unchanged"
        od.motion, od.displacement_m, od.rotation_deg = np.eye(4), np.zeros(3), 0.0
        return
    od.state = "moved"
    od.motion = object_motion(old_pts, found, up=up, voxel_size_m=vs)
    od.displacement_m = transform_points(od.motion, od.centroid_old[None])[0] - od.centroid_old
    R = od.motion[:3, :3]
    od.rotation_deg = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _surface_distance(a: np.ndarray, b: np.ndarray) -> float:
    """min(median d(a -> b), median d(b -> a)), nearest-neighbour distances."""
    da = cKDTree(b).query(a, k=1)[0]
    db = cKDTree(a).query(b, k=1)[0]
    return float(min(np.median(da), np.median(db)))


def _new_objects(new: Scene, by_key, claimed, look: dict, new_pts, on_old: cKDTree, adjacency, cfg):
    """Unmatched thing objects, adjacent pieces grouped: big enough, mostly off the old
    surfaces."""
    out = []
    r = cfg.surface_voxels * new.voxel_size_m
    free = [o.key for o in new.objects if not o.stuff and o.key not in claimed and o.key in by_key]
    size = {o.key: o.n_voxels for o in new.objects}
    for group in _adjacent_groups(adjacency, free, size):
        n = sum(new.object(k).n_voxels for k in group)
        if n < cfg.min_new_voxels:
            continue
        pts = np.concatenate([new_pts[k] for k in group])
        d, _ = on_old.query(pts, k=1, distance_upper_bound=r)
        frac = float(np.mean(np.isfinite(d)))
        if frac <= cfg.max_old_surface_fraction:
            o = new.object(group[0])
            members = [new.object(k) for k in group]
            c = np.average(
                [m.centroid for m in members], axis=0, weights=[m.n_voxels for m in members]
            )  # new frame
            out.append(
                NewObject(
                    o.key, o.class_name, n, c, look.get(o.key), by_key[o.key], frac, group[1:]
                )
            )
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
        for k in [n.key, *n.parts]:
            colors[vo == ids[k]] = COLORS["new"]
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
