"""Finding remembered objects in a new version of a space: the steps of
:func:`insitu.learn.diff.diff_versions` between the evidence and the result.

:class:`Matcher` pairs remembered objects with the new version's thing objects (one to one,
then grown by adjacent pieces, then unions of pieces); :func:`settle` tells unchanged from
moved and collects the fragments on the object's surface; :func:`occupied_fractions` and
:func:`new_groups` are the space checks of missing and new objects. Everything works in the
old version's frame. The algorithm and the reasons for its thresholds are in docs/diff.md.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from insitu.learn.evidence import (
    CUES,
    Evidence,
    ObjectShape,
    crop,
    cue_distances,
    evidence_scales,
    gather_evidence,
    merged_shape,
)
from insitu.learn.register import object_motion, rotation_angle, transform_points
from insitu.scene.geometry import voxel_edges
from insitu.scene.scene import Scene
from insitu.scene.structure import ROLES


def candidates(scene: Scene) -> list[str]:
    """Keys of the objects of ``scene`` a remembered object can be found as: all but the
    room's structure (floor, walls, ceiling: stuff objects of a class named by the role
    word, as :mod:`insitu.scene.objects` assigns them). An object-sized stuff object (an
    encoder that names a couch's cushion "fruit" or a chair's seat "platform") is a
    candidate: how a piece was named does not change what it is."""
    roles = set(ROLES.values())
    return [
        o.key
        for o in scene.objects
        if not (o.stuff and o.class_name.lower().split("-")[0].split(" ")[0] in roles)
    ]


@dataclass(frozen=True)
class Match:
    """A remembered object found in the new version.

    Attributes:
        matched: the new-version key it was matched to; parts: further keys, its fragments.
        in_place: the match was found where the object was.
        evidence: the scaled cue distances of the match (:meth:`Evidence.explain`).
        shared: the object was found as the part of ``matched`` on its old surface, a new
            object that is also another remembered object's match (the two are one segment
            on the new version; see :meth:`Matcher.match`).
    """

    matched: str
    parts: list[str]
    in_place: bool
    evidence: dict
    shared: bool = False

    @property
    def keys(self) -> list[str]:
        """All its new-version keys, the matched one first."""
        return [self.matched, *self.parts]


@dataclass(frozen=True)
class Placement:
    """Unchanged or moved, from a remembered object's old voxels and its found ones.

    Attributes:
        state: "unchanged" or "moved".
        centroid_new: (3,) centroid of the found voxels (old frame).
        surface_distance_m: min of the two directed median nearest-voxel distances.
        motion: (4, 4) estimated rigid motion (identity when unchanged).
        displacement_m: (3,) where the motion takes the old centroid, minus it.
        rotation_deg: the motion's rotation angle.
    """

    state: str
    centroid_new: np.ndarray
    surface_distance_m: float
    motion: np.ndarray
    displacement_m: np.ndarray
    rotation_deg: float


@dataclass(frozen=True)
class NewGroup:
    """Adjacent unmatched pieces of the new version that pass the space check as one object.

    Attributes:
        keys: its keys, largest object first; n_voxels: their total size.
        centroid_m: voxel-weighted centroid of the pieces (new frame).
        old_surface_fraction: fraction of its voxels on surfaces the old version still has.
    """

    keys: list[str]
    n_voxels: int
    centroid_m: np.ndarray
    old_surface_fraction: float


class Matcher:
    """Pairs remembered objects (``old``) with candidates of the new version (``new``).

    The cue scales are computed once, from the remembered objects against each other and
    against ``refs`` (the old version's other candidates), so every comparison (single
    objects, grown matches, unions, relocations) is on one scale.

    Args:
        old, new: the shapes compared (new ones with their points in the old frame).
        refs: further old-version shapes for the cue scales.
        model_distance: (len(old), len(new)) the in-situ model's distances.
        model_scale: the model's distance between two different objects.
        adjacency: new key -> adjacent new keys (:func:`object_adjacency`).
        radius_m: a point within this distance of a surface lies on it.
        in_place_fraction: share of a pair on each other's surface that makes it in place.
        match_in_place, match_elsewhere: largest combined distance of a pair in place / not.
        voxel_size_m: the scenes' voxel size (a cropped object is a voxel thick at least).
    """

    def __init__(
        self,
        old: Sequence[ObjectShape],
        new: Sequence[ObjectShape],
        *,
        refs: Sequence[ObjectShape],
        model_distance: np.ndarray,
        model_scale: float,
        adjacency: Mapping[str, set[str]],
        radius_m: float,
        in_place_fraction: float,
        match_in_place: float,
        match_elsewhere: float,
        voxel_size_m: float,
    ):
        self.old, self.new, self.model_distance = list(old), list(new), model_distance
        self.voxel_size_m = voxel_size_m
        self.adjacency, self.radius_m = adjacency, radius_m
        self.in_place_fraction = in_place_fraction
        self.bars = (match_in_place, match_elsewhere)
        self.scales = evidence_scales(self.old, [*self.old, *refs], model_scale)
        self.col = {x.key: j for j, x in enumerate(self.new)}
        self.claimed: set[str] = set()
        """New keys taken by a match (matched or a part)."""

    def match(self) -> dict[int, Match]:
        """Remembered object (index into ``old``) -> its match, for those found: one-to-one
        pairs with single new objects, each then grown by adjacent pieces, and the rest
        against unions of adjacent unmatched pieces."""
        matches = self._take(list(range(len(self.old))), [[x.key] for x in self.new])
        for i in sorted(matches):
            if not matches[i].shared:
                matches[i] = self._grow(i, matches[i])
        rows = [i for i in range(len(self.old)) if i not in matches]
        size = {x.key: x.n_voxels for x in self.new}
        free = [x.key for x in self.new if x.key not in self.claimed]
        groups = [g for g in adjacent_groups(self.adjacency, free, size) if len(g) > 1]
        if rows and groups:
            matches.update(self._take(rows, groups))
        return matches

    def relocate(self, rows: list[int], groups: list[list[str]], *, bar: float) -> dict[int, Match]:
        """Matches between remembered objects ``rows`` that left their place (found nowhere,
        their old surface vacated) and ``groups`` of new keys in space that was free (what
        would be reported new), judged on the object's own appearance: its colours and its
        extents, each within ``bar``, one to one and mutually nearest among them.

        The two spatial facts are evidence of a move that owes nothing to the encoder, whose
        cues are the weak ones here: in another context an object's features change (the
        model's and the features' cues then call it another object), and they are the
        same for a look-alike of its class that was added while it was removed. Mutual
        nearness keeps a removed object from taking an added one that falls within the bar
        while another fits better. docs/diff.md ("Matching") gives the measurements."""
        if not rows or not groups or bar <= 0:
            return {}
        ev, _ = self.evidence(rows, groups, place=False)
        own = ev.cues[[CUES.index("color"), CUES.index("shape")]].max(0)
        out = {}
        for a, b in assign(own, np.zeros(own.shape, bool), match_in_place=bar, match_elsewhere=bar):
            if own[a].argmin() != b or own[:, b].argmin() != a:
                continue
            out[rows[a]] = Match(groups[b][0], list(groups[b][1:]), False, ev.explain(a, b))
            self.claimed.update(groups[b])
        return out

    def evidence(
        self, rows: list[int], groups: list[list[str]], *, place: bool = True
    ) -> tuple[Evidence, np.ndarray | None]:
        """Evidence between old objects ``rows`` and new candidates, each the union of
        ``groups`` of new keys (the model's distance: the pieces' voxel-weighted mean), and
        which pairs are in place (None without ``place``)."""
        parts = [[self.new[self.col[k]] for k in g] for g in groups]
        shapes = [merged_shape(p, p[0].key) if len(p) > 1 else p[0] for p in parts]
        md = np.array(
            [
                [
                    np.average(
                        self.model_distance[i, [self.col[x.key] for x in p]],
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
        return ev, in_place(olds, shapes, radius_m=self.radius_m, fraction=self.in_place_fraction)

    def _where_it_was(
        self,
        ev: Evidence,
        rows: np.ndarray,
        olds: list[ObjectShape],
        shapes: list[ObjectShape],
        near: np.ndarray,
    ) -> tuple[Evidence, np.ndarray]:
        """The in-place pairs of the rows ``rows`` (``olds``: their shapes) weighed on the part
        of the new object that lies on the old object's surface: ``ev`` with those pairs'
        cues replaced by the part's (the model's cue stays the whole object's, its embedding
        being of the whole), and (n_old, n_new) the larger of the part's scaled feature and
        colour distances (inf for other pairs), what round 2 of :meth:`_take` decides on.

        On another day an object where it was can be one segment with something beside it,
        or the user remembered only the part of it the segmentation gave (a potted plant's
        pot, its leaves a piece named by a stuff class, which cannot be merged): the whole
        new object then differs in extents and colours from the remembered one, while its
        part where the old one was is that object. Only the features and the colours
        decide: the part is cut to the old object's surface, so its extents are the old
        object's whatever stands there (with ``bridge:lite0`` an added clock standing where
        a moved bottle was came within 0.47 of the bottle by the median of the part's four
        cues, its extents at 0.28 and its features at 0.66)."""
        cues = ev.cues.copy()
        cost = np.full(ev.combined.shape, np.inf)
        k = [CUES.index("feature"), CUES.index("color")]
        for r, o in zip(rows, olds, strict=True):
            for b in np.flatnonzero(near[r]):
                x = shapes[b]
                if x.voxel_features is None or x.voxel_colors is None:
                    continue
                d, _ = cKDTree(o.points).query(x.points, k=1, distance_upper_bound=self.radius_m)
                keep = np.isfinite(d)
                if keep.sum() < 3:
                    continue
                raw = cue_distances([o], [crop(x, keep, self.voxel_size_m)])[:, 0, 0]
                cues[1:, r, b] = raw / self.scales[1:]
                cost[r, b] = cues[k, r, b].max()
        return dataclasses.replace(ev, cues=cues), cost

    def _take(self, rows: list[int], groups: list[list[str]]) -> dict[int, Match]:
        """The matches of old objects ``rows`` among candidate ``groups``, in three rounds:

        1. pairs in place, one to one, within ``match_in_place``: an object found where it
           was, looking like itself, is that object (weighed together with the pairs
           elsewhere, two objects of one kind swap: on a day 2 of the demo room one of two
           bowls moved, and the encoder's and the extents' cues cannot tell them apart);
        2. for the rows left, pairs in place weighed on the part of the new object on the
           old object's surface (:meth:`_where_it_was`), within ``match_in_place``; a new
           object taken in round 1 is then *shared* (a book that is one segment with the
           table it lies on is found in the table's segment, the table keeping it);
        3. the rows left against the groups not taken, within ``match_elsewhere``.
        """
        ev, near = self.evidence(rows, groups)
        part, part_cost = ev, np.full(ev.combined.shape, np.inf)
        if near.any():
            left = np.flatnonzero(near.any(1))
            olds = [self.old[rows[a]] for a in left]
            part, part_cost = self._where_it_was(ev, left, olds, self._shapes(groups), near)
        out: dict[int, Match] = {}
        for a, b, shared in match_rounds(ev.combined, part_cost, near, *self.bars):
            # Round 2's pairs (over the bar whole, or sharing) were weighed on the part.
            round2 = near[a, b] and (shared or ev.combined[a, b] > self.bars[0])
            evidence = (
                part.explain(a, b) | {"part": round(float(part_cost[a, b]), 4)}
                if round2
                else ev.explain(a, b)
            )
            out[rows[a]] = Match(
                groups[b][0], list(groups[b][1:]), bool(near[a, b]), evidence, shared
            )
            if not shared:
                self.claimed.update(groups[b])
        return out

    def _shapes(self, groups: list[list[str]]) -> list[ObjectShape]:
        parts = [[self.new[self.col[k]] for k in g] for g in groups]
        return [merged_shape(p, p[0].key) if len(p) > 1 else p[0] for p in parts]

    def _grow(self, i: int, match: Match) -> Match:
        """The match with the adjacent unmatched pieces that bring it closer to remembered
        object ``i``, taken one at a time (an object cut into pieces on the new version)."""
        parts, evidence = list(match.parts), match.evidence
        while True:
            mine = [match.matched, *parts]
            trials = sorted({m for k in mine for m in self.adjacency[k]} - self.claimed)
            if not trials:
                break
            ev, _ = self.evidence([i], [[*mine, k] for k in trials], place=False)
            j = int(np.argmin(ev.combined[0]))
            if float(ev.combined[0, j]) > evidence["combined"]:
                break
            parts.append(trials[j])
            evidence = ev.explain(0, j)
            self.claimed.add(trials[j])
        return dataclasses.replace(match, parts=parts, evidence=evidence)


def settle(
    match: Match,
    old_points: np.ndarray,
    new_points: Mapping[str, np.ndarray],
    *,
    claimed: Collection[str],
    centroid_old: np.ndarray,
    move_threshold_m: float,
    up: np.ndarray,
    voxel_size_m: float,
    radius_m: float,
    fragment_fraction: float,
    old_colors: np.ndarray | None = None,
    new_colors: Mapping[str, np.ndarray] | None = None,
) -> tuple[Match, Placement]:
    """Unchanged or moved; then the unclaimed pieces of ``new_points`` (thing key -> old-frame
    voxel centres) lying mostly (``fragment_fraction``) on the surface the object has now (its
    old voxels after its motion) join it as fragments, and it is placed again. With the
    voxel colours (``old_colors`` (n, 3) of ``old_points``, ``new_colors`` by key), a piece
    must also have the colour of the part of the object it lies on
    (:data:`FRAGMENT_MAX_COLOR`): a book put on a remembered table lies on its old top, but
    is not a piece of it. Nor is a piece standing above the surface it lies on
    (:data:`FRAGMENT_MAX_RISE`): a book the colour of the table rests a voxel over its top,
    where a piece of the top lies on it."""

    def placed(m: Match) -> Placement:
        found = np.concatenate([new_points[k] for k in m.keys])
        return place(
            old_points, found, centroid_old=centroid_old, move_threshold_m=move_threshold_m,
            up=up, voxel_size_m=voxel_size_m,
        )  # fmt: skip

    placement = placed(match)
    # Each round's fragments refine the motion, which may bring further pieces onto the
    # surface (a moved chair found as its back alone: its seat lies a voxel off the surface
    # that the back's motion gives, and on the one the back and legs give).
    for _ in range(SETTLE_ROUNDS):
        surface = transform_points(placement.motion, old_points)
        tree = cKDTree(surface)
        pieces = []
        for k, pts in new_points.items():
            if k not in claimed and k not in match.keys:
                d, j = tree.query(pts, k=1, distance_upper_bound=radius_m)
                on = np.isfinite(d)
                if np.mean(on) < fragment_fraction:
                    continue
                rise = float(np.mean((pts[on] - surface[j[on]]) @ up)) / voxel_size_m
                if rise < FRAGMENT_MAX_RISE and (
                    old_colors is None
                    or new_colors is None
                    or _colour_distance(new_colors[k][on], old_colors[j[on]]) < FRAGMENT_MAX_COLOR
                ):
                    pieces.append(k)
        if not pieces:
            break
        match = dataclasses.replace(match, parts=[*match.parts, *pieces])
        placement = placed(match)
    return match, placement


SETTLE_ROUNDS = 3
"""Rounds of :func:`settle`'s fragment search (each with the motion of the pieces so far)."""

FRAGMENT_MAX_RISE = 0.5
"""A fragment's voxels stand on average less than this many voxels above (along ``up``) the
object's voxels they lie on. Voxels of one surface fused twice lie on the same grid cells
(a mean rise near 0: 0.00-0.02 voxels on the synthetic rooms' tables); a thing put on the
surface stands a whole voxel over it where it lies on it (0.86 for a 4 cm book at 3 cm)."""

FRAGMENT_MAX_COLOR = 0.15
"""A fragment's mean colour differs from that of the object's voxels it lies on by less than
this share of the colour cube's diagonal (the unit of the scene's segmentation and of its
resting rule: a piece unlike its support by 0.1 is an object on it); the margin above 0.1
leaves room for the exposure of another day's capture."""


def _colour_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Distance between the mean colours of (n, 3) colour sets, as a share of the cube's
    diagonal."""
    d = a.astype(np.float64).mean(0) - b.astype(np.float64).mean(0)
    return float(np.linalg.norm(d) / (255.0 * np.sqrt(3.0)))


def place(
    old_points: np.ndarray,
    found: np.ndarray,
    *,
    centroid_old: np.ndarray,
    move_threshold_m: float,
    up: np.ndarray,
    voxel_size_m: float,
) -> Placement:
    """Unchanged or moved (with the motion) from the old and the found voxels (old frame)."""
    centroid_new = found.mean(0)
    dist = surface_distance(old_points, found)
    if dist <= move_threshold_m:
        return Placement("unchanged", centroid_new, dist, np.eye(4), np.zeros(3), 0.0)
    motion = object_motion(old_points, found, up=up, voxel_size_m=voxel_size_m)
    displacement = transform_points(motion, centroid_old[None])[0] - centroid_old
    rotation_deg = float(np.degrees(rotation_angle(motion[:3, :3])))
    return Placement("moved", centroid_new, dist, motion, displacement, rotation_deg)


def surface_distance(a: np.ndarray, b: np.ndarray) -> float:
    """min(median d(a -> b), median d(b -> a)), nearest-neighbour distances."""
    da = cKDTree(b).query(a, k=1)[0]
    db = cKDTree(a).query(b, k=1)[0]
    return float(min(np.median(da), np.median(db)))


def in_place(
    old: Sequence[ObjectShape], new: Sequence[ObjectShape], *, radius_m: float, fraction: float
) -> np.ndarray:
    """(n_old, n_new) bool: the old object's surface is mostly (``fraction``) seen again as
    things, and the new object lies on it or covers it (a small piece on the spot of an
    object that moved away is not in place)."""
    out = np.zeros((len(old), len(new)), dtype=bool)
    if not old or not new:
        return out
    pts = np.concatenate([x.points for x in new])
    owner = np.repeat(np.arange(len(new)), [x.n_voxels for x in new])
    tree = cKDTree(pts)
    sizes = np.array([x.n_voxels for x in new], dtype=np.float64)
    for i, o in enumerate(old):
        d, j = tree.query(o.points, k=1, distance_upper_bound=radius_m)
        hit = np.isfinite(d)
        if hit.mean() < fraction:
            continue
        covered = np.bincount(owner[j[hit]], minlength=len(new)) / max(o.n_voxels, 1)
        near = cKDTree(o.points).query_ball_point(pts, radius_m, return_length=True) > 0
        on = np.bincount(owner[near], minlength=len(new)) / sizes
        out[i] = (covered >= fraction) | (on >= fraction)
    return out


def match_rounds(
    whole: np.ndarray,
    part: np.ndarray,
    near: np.ndarray,
    match_in_place: float,
    match_elsewhere: float,
) -> list[tuple[int, int, bool]]:
    """The rounds of :meth:`Matcher._take` on distances ``whole`` (old row, new column) and
    ``part`` (the in-place pairs weighed on the part of the new object on the old object's
    surface, see :meth:`Matcher._where_it_was`), ``near`` the in-place pairs: (row, column,
    shared).

    1. In-place pairs within ``match_in_place``, one to one.
    2. The rows left, in-place pairs by ``part`` within ``match_in_place``; a column taken in
       round 1 is then shared (its object holds both).
    3. The rows left against the columns not taken, within ``match_elsewhere``."""
    out: list[tuple[int, int, bool]] = []
    if whole.size == 0:
        return out
    inf = np.full(whole.shape, np.inf)
    first = _within(np.where(near, whole / match_in_place, inf))
    out += [(a, b, False) for a, b in first]
    taken = {b for _, b in first}
    left = np.setdiff1d(np.arange(whole.shape[0]), [a for a, _ in first])
    if left.size and near[left].any():
        second = _within(np.where(near[left], part[left] / match_in_place, inf[left]))
        out += [(int(left[i]), b, b in taken) for i, b in second]
        taken |= {b for _, b in second}
    left = np.setdiff1d(left, [a for a, _, _ in out])
    free = np.setdiff1d(np.arange(whole.shape[1]), sorted(taken))
    if left.size and free.size:
        third = _within(whole[np.ix_(left, free)] / match_elsewhere)
        out += [(int(left[i]), int(free[j]), False) for i, j in third]
    return out


def assign(
    combined: np.ndarray,
    in_place_pairs: np.ndarray,
    *,
    match_in_place: float,
    match_elsewhere: float,
) -> list[tuple[int, int]]:
    """One-to-one pairs (old row, new column), each within its bar (``match_in_place`` for an
    ``in_place_pairs`` pair, else ``match_elsewhere``): as many as fit their bars, of least
    total scaled distance among those."""
    if combined.size == 0:
        return []
    return _within(combined / np.where(in_place_pairs, match_in_place, match_elsewhere))


def _within(cost: np.ndarray) -> list[tuple[int, int]]:
    """The most pairs of cost <= 1, one to one, of least total cost among those."""
    ok = np.isfinite(cost) & (cost <= 1.0)
    if not ok.any():
        return []
    # A pair over its bar costs more than any set of pairs within: the assignment takes as
    # many pairs within as there can be before it lowers their total.
    big = 2.0 * min(cost.shape) + 1.0
    rows, cols = linear_sum_assignment(np.where(ok, cost, big))
    return [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if ok[i, j]]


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
    touching = a != b
    for x, y in np.unique(np.stack([a[touching], b[touching]], axis=1), axis=0).tolist():
        out[key_of[x]].add(key_of[y])
        out[key_of[y]].add(key_of[x])
    return out


def adjacent_groups(
    adjacency: Mapping[str, set[str]], keys: Sequence[str], size: Mapping[str, int]
) -> list[list[str]]:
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


def occupied_fractions(
    old_points: Mapping[str, np.ndarray], new_surface: np.ndarray, *, radius_m: float
) -> dict[str, float]:
    """Per object (key -> its old voxel centres), the fraction of its voxels within
    ``radius_m`` of ``new_surface`` (the new version's voxels in the old frame)."""
    if not old_points:
        return {}
    tree = cKDTree(new_surface)
    out = {}
    for key, pts in old_points.items():
        d, _ = tree.query(pts, k=1, distance_upper_bound=radius_m)
        out[key] = float(np.mean(np.isfinite(d)))
    return out


def new_groups(
    new: Scene,
    free: Sequence[str],
    *,
    adjacency: Mapping[str, set[str]],
    new_points: Mapping[str, np.ndarray],
    old_surface: cKDTree,
    radius_m: float,
    min_voxels: int,
    max_old_surface_fraction: float,
) -> list[NewGroup]:
    """The unmatched thing objects ``free`` grouped by adjacency: those of at least
    ``min_voxels`` voxels of which at most ``max_old_surface_fraction`` lies within
    ``radius_m`` of ``old_surface`` (surfaces the old version still has, old frame)."""
    out = []
    size = {o.key: o.n_voxels for o in new.objects}
    for group in adjacent_groups(adjacency, free, size):
        n = sum(new.object(k).n_voxels for k in group)
        if n < min_voxels:
            continue
        pts = np.concatenate([new_points[k] for k in group])
        d, _ = old_surface.query(pts, k=1, distance_upper_bound=radius_m)
        frac = float(np.mean(np.isfinite(d)))
        if frac <= max_old_surface_fraction:
            members = [new.object(k) for k in group]
            c = np.average(
                [m.centroid for m in members], axis=0, weights=[m.n_voxels for m in members]
            )  # new frame
            out.append(NewGroup(group, n, c, frac))
    return out
