"""The diff between two versions of a space: for each object the user remembered on the old
version, unchanged, moved or missing; and the objects that are new.

This module holds the result types, :func:`diff_versions` (evidence -> matching -> placement
-> space checks, in the old version's frame) and the diff's viewer colours. The steps live
in :mod:`insitu.learn.register` (version and per-object motion), :mod:`insitu.learn.evidence`
(how alike two objects are) and :mod:`insitu.learn.matching`; docs/diff.md explains the
algorithm and where its thresholds come from.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from insitu.learn.actions import Personalization
from insitu.learn.core import InsituModel
from insitu.learn.data import object_members
from insitu.learn.evidence import describe
from insitu.learn.matching import (
    Match,
    Matcher,
    Placement,
    candidates,
    new_groups,
    object_adjacency,
    occupied_fractions,
    settle,
)
from insitu.learn.register import Registration, register_scenes, up_axis
from insitu.learn.reid import Identification, between_object_distance, identify_with_distances
from insitu.scene.colors import paint_objects
from insitu.scene.scene import Scene

STATES = ("unchanged", "moved", "missing")


@dataclass(frozen=True)
class DiffConfig:
    """Thresholds of :func:`diff_versions` (docs/diff.md gives their reasons)."""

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

    Both bars hold on five synthetic day-1 / day-2 rooms (seeds 21 and 7 of
    ``benchmarks/insitu_learning.py`` with the oracle encoder and with ``bridge:lite0``, and
    the demo room at 4 cm with sensor effects), the user played from the ground truth: the
    same object where it was came within 0.22 of itself, a moved object matched here within
    0.26, and the nearest object to a removed one was no closer than 0.43. The distances
    are scaled by the scan's own object differences (see :mod:`insitu.learn.evidence`), so
    the bars do not depend on the encoder. Objects moved far that the encoder sees
    differently (0.61 with ``bridge:lite0``) are found by ``match_relocated``."""
    match_relocated: float = 0.7
    """Largest scaled colour and extents distances between a remembered object found
    nowhere whose old place is vacated and an object standing where space was free (one
    that would be new), mutually nearest: the object moved there (see
    :meth:`insitu.learn.matching.Matcher.relocate`). On the same five rooms the objects
    moved were within 0.49 of themselves on both cues, every other such pair (a removed
    object and an added one, often of its class) at 1.00 or more on one of them; 0.7 is
    about their geometric mean."""
    max_old_surface_fraction: float = 0.5
    """An unmatched object is new only if at most this fraction of it lies on old surfaces
    (a new object takes space that was free; see docs/diff.md)."""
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
        surface_distance_m: the smaller of the two directed median nearest-voxel
            distances between its old and its found voxels (None when missing).
        centroid_old: (3,) old-frame centroid; centroid_new: (3,) found centroid in the old
            frame (None when missing).
        motion: (4, 4) estimated rigid motion in the old frame (identity unless moved).
        identification: the model's output for the matched object.
        evidence: the scaled cue distances of the match (see :mod:`insitu.learn.evidence`).
        in_place: the match was found where the object was (see docs/diff.md).
        shared: found as the part of ``matched`` on its old surface, a new object that is
            another remembered object's match too (one segment on the new version).
        occupied_fraction: for a missing object, the fraction of its old voxels that have a
            surface of the new version within ``surface_voxels``: high means something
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
    shared: bool = False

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
            "shared": self.shared,
        }


@dataclass
class NewObject:
    """An object of the new version that is not a remembered one (see docs/diff.md)."""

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
    """The diff of a new version against an old one (see docs/diff.md)."""

    objects: list[ObjectDiff]
    new: list[NewObject]
    registration: Registration
    move_threshold_m: float
    identifications: list[Identification] = field(default_factory=list)
    """The model's output for every thing object of the new version."""
    lookalikes: list[NewObject] = field(default_factory=list)
    """Objects (of at least ``min_new_voxels``) the model takes for a remembered object that
    was found elsewhere; those that pass the space check are in :attr:`new` too."""
    stuff: frozenset[str] = frozenset()
    """Keys of the new version's stuff objects among the matches (pieces named by a stuff
    class can be found, but a stuff object cannot be merged: :meth:`carry_forward` leaves
    them out of the merges it writes)."""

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
        object found there: its fragments merged into it (but pieces named by a stuff class,
        which cannot be merged), the object remembered under its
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
            if o.shared:  # its key is another remembered object's: it cannot carry two labels
                continue
            src = {"carried_from": {"version": base, "key": o.key}}
            parts = [k for k in o.parts if k not in self.stuff]
            if parts and o.matched not in self.stuff:
                out.append({"action": "merge", "keys": [o.matched, *parts], **src})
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
    things = candidates(new)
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
    old_pts: dict[str, np.ndarray] = {}
    results: list[ObjectDiff] = []
    trained: list[tuple[int, int]] = []  # (index into results, class index)
    for key, t in personalization.tracked.items():
        o = old.object(key)
        old_pts[key] = np.asarray(old.voxel_coords)[old_mem[o.object_id]] * vs
        entry = model.labels.get(t.label)
        state = "untrained" if entry is None or not entry.active else "missing"
        results.append(
            ObjectDiff(key, t.label, t.name, o.class_name, state, centroid_old=old_pts[key].mean(0))
        )
        if state == "missing":
            trained.append((len(results) - 1, entry.index))
    old_shapes = describe(old, old_mem, [results[i].key for i, _ in trained])
    new_shapes = [
        dataclasses.replace(x, points=new_pts[x.key]) for x in describe(new, new_mem, things)
    ]
    new_colors = {x.key: x.voxel_colors for x in new_shapes}
    claimed: set[str] = set()
    r = cfg.surface_voxels * vs
    adjacency = object_adjacency(new, things)
    matcher = None
    up = up_axis(old)

    def found(matches: dict[int, Match]) -> None:
        """Place each match (unchanged or moved, fragments) into ``results``."""
        for i in sorted(matches):
            j = trained[i][0]
            match, placement = settle(
                matches[i],
                old_shapes[i].points,
                new_pts,
                claimed=claimed,
                centroid_old=results[j].centroid_old,
                move_threshold_m=thr,
                up=up,
                voxel_size_m=vs,
                radius_m=r,
                fragment_fraction=cfg.in_place_fraction,
                old_colors=old_shapes[i].voxel_colors,
                new_colors=new_colors,
            )
            claimed.update(match.parts)
            results[j] = _found(results[j], match, placement)

    if trained and new_shapes:
        refs = describe(
            old,
            old_mem,
            [k for k in candidates(old) if k not in personalization.tracked],
        )
        matcher = Matcher(
            old_shapes,
            new_shapes,
            refs=refs,
            model_distance=np.stack(
                [class_dist[[row_of[k] for k in things], c] for _, c in trained]
            ),
            model_scale=between_object_distance(model),
            adjacency=adjacency,
            radius_m=r,
            in_place_fraction=cfg.in_place_fraction,
            match_in_place=cfg.match_in_place,
            match_elsewhere=cfg.match_elsewhere,
            voxel_size_m=vs,
        )
        matches = matcher.match()
        claimed = matcher.claimed
        found(matches)
    new_surface = reg.apply(np.asarray(new.voxel_coords) * new.voxel_size_m)
    occupied = occupied_fractions(
        {od.key: old_pts[od.key] for od in results if od.state == "missing"},
        new_surface,
        radius_m=r,
    )
    # Surfaces the old version still has: all but those of remembered objects now gone.
    gone = [old.object(od.key).object_id for od in results if od.state in ("missing", "moved")]
    still = cKDTree(np.asarray(old.voxel_coords)[~np.isin(old.voxel_object, gone)] * vs)

    def groups_now():
        return new_groups(
            new,
            [k for k in things if k not in claimed],
            adjacency=adjacency,
            new_points=new_pts,
            old_surface=still,
            radius_m=r,
            min_voxels=cfg.min_new_voxels,
            max_old_surface_fraction=cfg.max_old_surface_fraction,
        )

    groups = groups_now()
    if matcher is not None and groups:
        # An object found nowhere whose place is vacated, and an object where space was free:
        # moved, when the two look alike (docs/diff.md, "Matching").
        left = [
            i
            for i, (j, _) in enumerate(trained)
            if results[j].state == "missing" and occupied[results[j].key] < cfg.in_place_fraction
        ]
        relocated = matcher.relocate(left, [g.keys for g in groups], bar=cfg.match_relocated)
        if relocated:
            found(relocated)
            groups = groups_now()
    results = [
        dataclasses.replace(od, occupied_fraction=occupied[od.key]) if od.state == "missing" else od
        for od in results
    ]
    labels_of = {e.index: e.label for e in model.labels.entries}
    tracked_index = {c for _, c in trained}
    look = {
        k: labels_of[by_key[k].index]
        for k in things
        if k not in claimed and by_key[k].index in tracked_index
    }
    new_list = [
        NewObject(
            g.keys[0],
            new.object(g.keys[0]).class_name,
            g.n_voxels,
            g.centroid_m,
            resembles=look.get(g.keys[0]),
            identification=by_key[g.keys[0]],
            old_surface_fraction=g.old_surface_fraction,
            parts=g.keys[1:],
        )
        for g in groups
    ]
    lookalikes = [
        NewObject(o.key, o.class_name, o.n_voxels, np.array(o.centroid), look[o.key], by_key[o.key])
        for o in new.objects
        if o.key in look and o.n_voxels >= cfg.min_new_voxels
    ]
    stuff = frozenset(
        k for od in results if od.matched for k in [od.matched, *od.parts] if new.object(k).stuff
    )
    return Diff(results, new_list, reg, thr, ids, lookalikes, stuff)


def _found(od: ObjectDiff, match: Match, placement: Placement) -> ObjectDiff:
    """``od`` found as ``match``, unchanged or moved as ``placement`` says."""
    return dataclasses.replace(
        od,
        state=placement.state,
        matched=match.matched,
        parts=list(match.parts),
        in_place=match.in_place,
        shared=match.shared,
        evidence=match.evidence,
        centroid_new=placement.centroid_new,
        surface_distance_m=placement.surface_distance_m,
        motion=placement.motion,
        displacement_m=placement.displacement_m,
        rotation_deg=placement.rotation_deg,
        occupied_fraction=None,
    )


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
    ids = {o.key: o.object_id for o in new.objects}
    paint: dict[int, tuple[int, int, int]] = {}
    for od in diff.objects:
        if od.state in ("unchanged", "moved") and od.matched:
            paint.update((ids[k], COLORS[od.state]) for k in [od.matched, *od.parts])
    for n in diff.new:
        paint.update((ids[k], COLORS["new"]) for k in [n.key, *n.parts])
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
    return DiffView(paint_objects(new, paint, fade=fade), missing)
