"""Objects from surface voxels, two ways.

- ``segments`` (default): geometry first. The room's structure (floor, walls, ceiling) is found
  as planes (:mod:`insitu.scene.structure`); the rest of the surface is over-segmented
  (:mod:`insitu.scene.segment`); each segment is named by its calibrated class evidence pooled
  over all its voxels, small segments with weak evidence take their neighbours' name, adjacent
  segments with the same name become one object, and small pieces join the nearby object of
  their name. Objects follow surfaces, and one voxel's noisy argmax no longer starts an object
  of its own.
- ``flood``: the paper's method, per-voxel argmax then 26-connected components of one class.

Both return ``(voxel_object (N,) int32, voxel_class (N,) int16, objects)``; a stuff class is
one object holding all its voxels.
"""

from __future__ import annotations

from collections import Counter

import cc3d
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from insitu.models.vocabulary import Vocabulary
from insitu.scene.calibrate import confident_class
from insitu.scene.scene import SceneObject
from insitu.scene.segment import SegmentConfig, edge_weights, felzenszwalb
from insitu.scene.structure import NONE, ROLES, Structure, role_classes


def flood_objects(
    coords, voxel_class, probs, colors, vocab: Vocabulary, vs: float, min_voxels: int
):
    """26-connected components of same-class voxels (``voxel_class`` -1: none)."""
    n = len(coords)
    labelled = voxel_class >= 0
    comp = np.zeros(n, dtype=np.int64)
    if labelled.any():
        lo = coords.min(0)
        grid = np.zeros(tuple(coords.max(0) - lo + 1), dtype=np.uint32)
        idx = coords[labelled] - lo
        grid[idx[:, 0], idx[:, 1], idx[:, 2]] = voxel_class[labelled].astype(np.uint32) + 1
        comp_grid = cc3d.connected_components(grid, connectivity=26)
        comp[labelled] = comp_grid[idx[:, 0], idx[:, 1], idx[:, 2]]
    group = _stuff_classes_whole(comp, voxel_class, vocab)
    return _objects_from_groups(group, voxel_class, coords, probs, colors, vocab, vs, min_voxels)


def segment_objects(
    coords, points, normals, colors, features, q, structure: Structure, edges, vocab: Vocabulary, vs: float,
    *, min_voxels: int, min_ratio: float, config: SegmentConfig, up: np.ndarray | None = None,
    feature_rows: np.ndarray | None = None,
):  # fmt: skip
    """Geometry-first objects (see the module docstring).

    Args:
        features: (N, D) per voxel, or with ``feature_rows`` ((N,) row of each voxel) a
        table of rows shared by voxels (the scene's cells);
        q: (N, C) calibrated class probabilities; structure: the room's planes and roles;
        edges: (E, 2) 26-adjacent voxel pairs; min_ratio: see
        :func:`~insitu.scene.calibrate.confident_class`; up: (3,) unit vector against
        gravity (small segments resting on an up-facing support then stay objects of their
        own, see :func:`_resting_segments`).
    """
    n = len(coords)
    role = structure.role.copy()
    voxel_class = np.full(n, -1, np.int64)
    group = np.zeros(n, np.int64)
    role_class = role_classes(vocab)
    # Over-segment what is not structure; segments lying on a structure plane and touching
    # its voxels are structure too (corners, clutter-occluded strips, noisy normals).
    free = role == NONE
    same = free[edges[:, 0]] & free[edges[:, 1]]
    e = edges[same]
    w = edge_weights(points, normals, colors, features, e, config, feature_rows)
    min_size = max(2, int(round(config.min_segment_area_m2 / vs**2)))
    seg = felzenszwalb(n, e, w, k=config.k, min_size=min_size)
    small_voxels = round(SMALL_SEGMENT_M2 / vs**2)
    _absorb_into_structure(role, seg, points, normals, edges, structure, small_voxels=small_voxels)
    if up is not None:
        seg = _split_protrusions(
            seg, points, normals, up, role == NONE, e, tol=structure.tolerance_m,
            min_size=min_size, support_voxels=small_voxels,
        )  # fmt: skip
    # Structure: each role one group, named by the best of its vocabulary classes.
    for r, classes in role_class.items():
        members = role == r
        if classes.size and members.any():
            best = classes[np.argmax(q[members][:, classes].sum(0))]
            voxel_class[members] = best
    # The rest: segments, named by their pooled evidence, then same-named neighbours joined.
    free = role == NONE
    e = e[free[e[:, 0]] & free[e[:, 1]]]
    n_seg = int(seg.max()) + 1 if n else 0
    pooled, size = _pooled(q, seg, free, n_seg)
    seg_class = confident_class(pooled, min_ratio=min_ratio)
    small = size < small_voxels
    seg_class = _smooth_small_segments(seg_class, pooled, small, seg[e[:, 0]], seg[e[:, 1]])
    voxel_class[free] = seg_class[seg[free]]
    # Join adjacent segments of one class, then same-class pieces a gap apart (an object cut
    # in two by occlusion or by the structure between its parts).
    resting, cut = (
        _resting_segments(
            seg,
            points,
            normals,
            colors,
            up,
            free,
            e,
            small,
            tol=structure.tolerance_m,
            voxel_size_m=vs,
        )
        if up is not None
        else (np.zeros(n_seg, bool), np.zeros(len(e), bool))
    )
    comp = _same_class_components(n, e[~cut], seg, seg_class)
    comp = _join_fragments(
        comp, voxel_class, points, free, gap_m=max(2 * vs, 0.15), small_voxels=small_voxels,
        anchored=free & resting[seg],
    )  # fmt: skip
    # A joined object is named by the evidence pooled over all of it.
    named = free & (voxel_class >= 0)
    pooled, _ = _pooled(q, comp, named, int(comp.max()) + 1 if n else 0)
    best = confident_class(pooled, min_ratio=min_ratio)[comp]
    voxel_class[named] = np.where(best[named] >= 0, best[named], voxel_class[named])
    group[free] = comp[free] + 1
    group = _stuff_classes_whole(group, voxel_class, vocab)
    for r, classes in role_class.items():
        # Structure: one stuff object per role, with the segments its classes won (keys past
        # the stuff classes' own).
        group[(role == r) | (free & np.isin(voxel_class, classes))] = -(len(vocab) + r)
    group[voxel_class < 0] = 0
    return _objects_from_groups(group, voxel_class, coords, q, colors, vocab, vs, min_voxels)


def _pooled(q, labels, mask, n_labels):
    """(n_labels, C) mean of ``q`` rows over the voxels in ``mask`` per label, and the counts."""
    rows = labels[mask]
    # A sparse (labels x voxels) sum: the rows added in voxel order, as np.add.at does, at a
    # twentieth of its time (which was most of a live scene's build).
    member = csr_matrix(
        (np.ones(len(rows)), (rows, np.arange(len(rows)))), shape=(n_labels, len(rows))
    )
    # float64 sums a slice of columns at a time: a float64 copy of all rows at once was the
    # largest temporary of a 2 cm scene's build.
    cols = np.flatnonzero(mask)
    sums = np.empty((n_labels, q.shape[1]), np.float64)
    for c in range(0, q.shape[1], 16):
        sums[:, c : c + 16] = member @ np.asarray(q[cols, c : c + 16], dtype=np.float64)
    size = np.bincount(rows, minlength=n_labels)
    sums /= np.maximum(size, 1)[:, None]  # in place: as large as the labels' count x C
    return sums, size


def _stuff_classes_whole(group, voxel_class, vocab: Vocabulary) -> np.ndarray:
    """Groups where every voxel of a stuff class is in one group ``-(class + 1)``."""
    stuff = np.asarray(vocab.stuff)[np.maximum(voxel_class, 0)] & (voxel_class >= 0)
    return np.where(stuff, -(voxel_class.astype(np.int64) + 1), group)


def _absorb_into_structure(
    role, seg, points, normals, edges, structure: Structure, *, small_voxels: int, share=0.6
) -> None:
    """Segments with at least ``share`` of their voxels on a plane of a role (normals
    agreeing), that touch voxels of that role, take the role; so do small islands whose
    boundary is almost all structure and that lie mostly on its planes (``role`` updated in
    place)."""
    free = role == NONE
    n_seg = int(seg.max()) + 1 if len(seg) else 0
    size = np.bincount(seg[free], minlength=n_seg)
    a, b = edges[:, 0], edges[:, 1]

    def edges_to(r: int) -> np.ndarray:
        """(n_seg,) edges from each free segment to voxels of role ``r``."""
        out = np.bincount(seg[a[free[a] & (role[b] == r)]], minlength=n_seg)
        return out + np.bincount(seg[b[free[b] & (role[a] == r)]], minlength=n_seg)

    for r in ROLES:
        on = np.bincount(seg[structure.near(points, normals, r) & free], minlength=n_seg)
        absorb = (edges_to(r) > 0) & (on >= share * np.maximum(size, 1)) & (size > 0)
        role[free & absorb[seg]] = r
        free = role == NONE
    # Islands: small segments whose boundary is almost all structure (a scrap in a corner),
    # lying mostly on its planes whatever their normals, join the role they share most
    # boundary with.
    to_role = np.zeros((len(ROLES) + 1, n_seg))
    for r in ROLES:
        to_role[r] = edges_to(r)
    inner = free[a] & free[b] & (seg[a] != seg[b])
    to_free = np.bincount(seg[a[inner]], minlength=n_seg) + np.bincount(
        seg[b[inner]], minlength=n_seg
    )
    structural = to_role.sum(0)
    near = np.zeros(len(points), bool)
    for r in ROLES:
        near |= structure.near(points, None, r)
    on_any = np.bincount(seg[near & free], minlength=n_seg)
    island = (size < small_voxels) & (structural > 0) & (structural >= 9 * to_free)
    island &= on_any >= share * np.maximum(size, 1)
    best = to_role.argmax(0)
    take = free & island[seg]
    role[take] = best[seg[take]]


SUPPORT_MAX_TILT_DEG = 25.0
"""A voxel faces up when its normal is within this angle of up; a support (a table top, a
shelf) is a segment most of whose voxels do."""


def _facing_up(s_of, normals, up, n_seg: int) -> tuple[np.ndarray, np.ndarray]:
    """Whether each voxel (of segment ``s_of``, with ``normals``) faces up, and per segment
    the share of its voxels that do: the share, not the mean normal, since a table top's rim
    and noisy normals at coarse voxels pull its mean normal past the angle while most of it
    faces up."""
    up_facing = normals @ up > np.cos(np.radians(SUPPORT_MAX_TILT_DEG))
    size = np.maximum(np.bincount(s_of, minlength=n_seg), 1)
    return up_facing, np.bincount(s_of, weights=up_facing, minlength=n_seg) / size


def _split_protrusions(
    seg, points, normals, up, free, edges, *, tol: float, min_size: int, support_voxels: int
):
    """Segments with the parts of supports that stand above them split off.

    A support (a segment of at least ``support_voxels`` most of whose voxels face up: a table
    top, a shelf, as :func:`_resting_segments` has them) is flat: its voxels more than
    ``tol`` above its level (the median height of its up-facing voxels) are something on it
    that the over-segmentation joined to it, a book whose sides blend into the table's colour
    over a voxel. Each connected group of at least ``min_size`` such
    voxels becomes a segment of its own (labels past the existing ones); smaller groups
    stay.
    """
    n_seg = int(seg.max()) + 1 if len(seg) else 0
    f = np.flatnonzero(free)
    s_of = seg[f]
    size = np.bincount(s_of, minlength=n_seg)
    up_facing, facing = _facing_up(s_of, normals[f], up, n_seg)
    support = (facing > 0.5) & (size >= support_voxels)
    h = points[f] @ up
    level = np.full(n_seg, np.inf)
    cand = np.flatnonzero(support[s_of] & up_facing)
    if cand.size == 0:
        return seg
    order = cand[np.lexsort((h[cand], s_of[cand]))]  # by segment, then height
    segs, first, count = np.unique(s_of[order], return_index=True, return_counts=True)
    level[segs] = h[order[first + count // 2]]
    above = np.zeros(len(seg), bool)
    above[f] = support[s_of] & (h > level[s_of] + tol)
    if not above.any():
        return seg
    # Connected groups of raised voxels within one support segment.
    a, b = edges[:, 0], edges[:, 1]
    keep = above[a] & above[b] & (seg[a] == seg[b])
    idx = np.flatnonzero(above)
    local = np.full(len(seg), -1, np.int64)
    local[idx] = np.arange(len(idx))
    graph = csr_matrix(
        (np.ones(int(keep.sum())), (local[a[keep]], local[b[keep]])), shape=(len(idx), len(idx))
    )
    _, comp = connected_components(graph, directed=False)
    comp_size = np.bincount(comp)
    big = comp_size[comp] >= min_size
    out = seg.copy()
    new_label = np.unique(comp[big], return_inverse=True)[1] if big.any() else comp[:0]
    out[idx[big]] = n_seg + new_label
    return out


def grid_steps(tol_m: float, voxel_size_m: float) -> tuple[float, float]:
    """``tol_m`` moved off the voxel grid: ``(within, beyond)``, half a voxel past the
    whole number of voxels ``tol_m`` holds, and half a voxel short of the whole number that
    reaches it. Height differences between voxel centres on level surfaces come in whole
    voxels and the tolerance is often exactly one, so a comparison at the step itself was
    decided by float noise (room 42's moved bottle joined its table over 0.04 mm); against
    ``within`` a step equal to ``tol_m`` counts as within it, against ``beyond`` as past it."""
    steps = tol_m / voxel_size_m
    within = (np.floor(steps + 1e-6) + 0.5) * voxel_size_m
    beyond = (max(np.ceil(steps - 1e-6), 1.0) - 0.5) * voxel_size_m
    return float(within), float(beyond)


SMALL_SEGMENT_M2 = 0.05
"""Segments and object pieces smaller than this are fragments unless their evidence says
otherwise (see :func:`_smooth_small_segments`, :func:`_join_fragments`)."""


def _smooth_small_segments(
    seg_class, pooled, small, a, b, *, keep_ratio: float = 4.0, rounds: int = 3
):
    """Small segments take the class of the neighbour they share most boundary with, unless
    their own evidence for their class is ``keep_ratio`` times their evidence for that one: a
    cup on a table keeps its name (its evidence says cup, not table), a patch of noise on a
    chair's back whose evidence is flat becomes chair. Unnamed small segments join too."""
    seg_class = seg_class.copy()
    cross = a != b
    a, b = a[cross], b[cross]
    pairs, counts = np.unique(np.stack([np.r_[a, b], np.r_[b, a]], 1), axis=0, return_counts=True)
    for _ in range(rounds):
        nb_class = seg_class[pairs[:, 1]]
        ok = small[pairs[:, 0]] & (nb_class >= 0)
        if not ok.any():
            break
        src, cls, cnt = pairs[ok, 0], nb_class[ok], counts[ok]
        # Boundary per (segment, neighbour class); the best class per segment.
        keys, inv = np.unique(np.stack([src, cls], 1), axis=0, return_inverse=True)
        total = np.bincount(inv.ravel(), weights=cnt)
        order = np.lexsort((-total, keys[:, 0]))
        first = np.r_[True, keys[order[1:], 0] != keys[order[:-1], 0]]
        s, c = keys[order[first], 0], keys[order[first], 1]
        own = seg_class[s]
        own_q = np.where(own >= 0, pooled[s, np.maximum(own, 0)], 0.0)
        change = (c != own) & (own_q < keep_ratio * pooled[s, c])
        if not change.any():
            break
        seg_class[s[change]] = c[change]
    return seg_class


RESTING_MIN_COLOR = 0.1
"""A small piece resting at a support's edge must differ from it in mean colour by at least
this share of the colour cube's diagonal (the unit of
:func:`~insitu.scene.segment.edge_weights`) to be an object on it: a chair's backrest on its
seat has the seat's colour. Inside the support's footprint colour does not decide (a wooden
bowl on a wooden table; room 21's cup was 0.05 from the table's wood)."""
RESTING_MIN_STACKED = 0.5
"""Two adjacent resting pieces are one object when the horizontal footprint of one overlaps
this share of the other's (a cup's rim over its inside, a bottle's neck over its body, a
laptop's lid over its base); pieces side by side are objects side by side (on the demo room's
table a bottle and two bowls, each resting, met at footprint overlaps of 0 to 0.16)."""


def _resting_segments(
    seg, points, normals, colors, up, free, edges, small, *, tol: float, voxel_size_m: float
):
    """Segments resting on a support: adjacent to a larger segment most of whose voxels face
    up (a table top, a shelf), protruding above it by more than ``tol``, reaching nowhere
    below it (a cup, a bowl, a book; not the table's own edge or legs, which reach below its
    top), and either inside its footprint (:func:`_inside`) or small and unlike in colour
    every support they rest on (:data:`RESTING_MIN_COLOR`). Such a segment is an object on
    the support even when its fused evidence is the support's (a stride-32 cell sees the cup
    and the table as one patch).

    Returns ``(resting (n_seg,) bool, cut (E,) bool)``: the resting segments, and the edges
    between them and any segment that is not resting, or another resting one beside them
    rather than over or under them (:data:`RESTING_MIN_STACKED`): never joined by name."""
    n_seg = len(small)
    f = np.flatnonzero(free)
    s_of = seg[f]
    h = points[f] @ up
    size = np.maximum(np.bincount(s_of, minlength=n_seg), 1)
    _, facing = _facing_up(s_of, normals[f], up, n_seg)
    level = np.bincount(s_of, weights=h, minlength=n_seg) / size
    colour = np.stack(
        [np.bincount(s_of, weights=colors[f, c].astype(np.float64), minlength=n_seg) for c in range(3)],
        axis=1,
    ) / size[:, None]  # fmt: skip
    lo, hi = np.full(n_seg, np.inf), np.full(n_seg, -np.inf)
    np.minimum.at(lo, s_of, h)
    np.maximum.at(hi, s_of, h)
    # Horizontal footprints: the voxels in the plane about up, and each segment's rectangle.
    flat = points[f] @ _plane_frame(up)
    foot_lo, foot_hi = np.full((n_seg, 2), np.inf), np.full((n_seg, 2), -np.inf)
    np.minimum.at(foot_lo, s_of, flat)
    np.maximum.at(foot_hi, s_of, flat)
    support = ~small & (facing > 0.5)
    a, b = seg[edges[:, 0]], seg[edges[:, 1]]
    # (piece, support) segment pairs across an edge, each once.
    both = np.concatenate([np.stack([a, b], 1), np.stack([b, a], 1)])
    both = both[support[both[:, 1]] & (size[both[:, 0]] < size[both[:, 1]])]
    pairs = np.unique(both[:, 0] * n_seg + both[:, 1])
    x, y = pairs // n_seg, pairs % n_seg
    # Off the grid, in the piece's favour: its voxels one tolerance below the support's
    # level are the support's rim that the over-segmentation gave it, one tolerance above
    # it stands on it.
    within, beyond = grid_steps(tol, voxel_size_m)
    rests = (x != y) & (lo[x] >= level[y] - within) & (hi[x] > level[y] + beyond)
    x, y = x[rests], y[rests]
    alike = (
        np.linalg.norm(colour[x] - colour[y], axis=1) / (255.0 * np.sqrt(3.0)) < RESTING_MIN_COLOR
    )
    inside = _inside(
        s_of, flat, foot_lo, foot_hi, x, y, margin_m=RESTING_MARGIN_VOXELS * voxel_size_m
    )
    # A piece inside a support's footprint is an object on it whatever its size or colour (a
    # wooden bowl or a book on a wooden table); at the support's edge it is one only when it
    # is small and unlike the support, so a chair's backrest on its seat stays the chair's.
    on = inside | (small[x] & ~alike)
    part = ~inside & small[x] & alike
    resting = np.zeros(n_seg, bool)
    resting[x[on]] = True
    resting[x[part]] = False  # part of a support it rests on
    # A resting object joins only other resting pieces (a cup's rim and its inside), not the
    # support's small scraps around it, through which two cups would become one; and only
    # those stacked with it: on a table objects stand side by side, each named "table" by
    # an encoder that sees them in one patch with it, and would join each other by name.
    cut = resting[a] != resting[b]
    both = np.flatnonzero(resting[a] & resting[b] & (a != b))
    if both.size:
        cut[both] = ~_stacked(foot_lo, foot_hi, a[both], b[both], voxel_size_m)
    return resting, cut


RESTING_MARGIN_VOXELS = 1.5
"""A support reaches past a piece's footprint on a side when it extends this many voxels
beyond it there (a voxel of fusion noise is not a reach)."""
RESTING_MAX_SPAN = 0.5
"""A piece inside a support's footprint spans at most this share of the support's extent
along either horizontal axis: a cup at a table's edge is compact against it, a backrest along
its seat's rear edge spans the seat."""


def _plane_frame(up: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal axes of the horizontal plane about ``up``."""
    t = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    t /= np.linalg.norm(t)
    return np.stack([t, np.cross(up, t)], axis=1)


def _inside(s_of, flat, foot_lo, foot_hi, x, y, *, margin_m: float) -> np.ndarray:
    """(len(x),) bool: segment ``x[i]`` lies inside the footprint of segment ``y[i]``
    (``flat``: the horizontal coordinates of voxels of segments ``s_of``; ``foot_lo``,
    ``foot_hi``: each segment's rectangle): ``y`` reaches past ``x`` by more than
    ``margin_m`` on three of the four sides at least, each side counted within the piece's
    span across it, and ``x`` spans at most :data:`RESTING_MAX_SPAN` of ``y`` along both
    axes. A cup amid a table top or at its edge; not a backrest along the rear edge of its
    seat."""
    out = np.zeros(len(x), bool)
    if not len(x):
        return out
    keep = np.isin(s_of, y)
    order = np.argsort(s_of[keep], kind="stable")
    pts, owner = flat[keep][order], s_of[keep][order]
    start = np.searchsorted(owner, np.arange(len(foot_lo) + 1))
    for i, (sx, sy) in enumerate(zip(x, y, strict=True)):
        lo, hi = foot_lo[sx], foot_hi[sx]
        if np.any(hi - lo > RESTING_MAX_SPAN * (foot_hi[sy] - foot_lo[sy])):
            continue
        py = pts[start[sy] : start[sy + 1]]
        sides = 0
        for axis in (0, 1):
            across = 1 - axis
            along = py[(py[:, across] >= lo[across]) & (py[:, across] <= hi[across]), axis]
            if along.size:
                sides += int(along.min() < lo[axis] - margin_m)
                sides += int(along.max() > hi[axis] + margin_m)
        out[i] = sides >= 3
    return out


def _stacked(foot_lo, foot_hi, x, y, voxel_size_m: float) -> np.ndarray:
    """(len(x),) bool: segments ``x[i]`` and ``y[i]`` overlap in their horizontal footprints
    (their rectangles ``foot_lo``..``foot_hi``, a voxel wide at least) by
    :data:`RESTING_MIN_STACKED` of the smaller one."""
    lo, hi = foot_lo - voxel_size_m / 2, foot_hi + voxel_size_m / 2
    side = np.clip(np.minimum(hi[x], hi[y]) - np.maximum(lo[x], lo[y]), 0.0, None)
    area = lambda s: np.prod(hi[s] - lo[s], axis=1)  # noqa: E731
    return side.prod(1) >= RESTING_MIN_STACKED * np.minimum(area(x), area(y))


def _join_fragments(
    comp, voxel_class, points, free, *, gap_m: float, small_voxels: int, anchored=None
):
    """Each small component (fewer than ``small_voxels``: a leg cut off where the seat's
    underside was never seen, a strip behind an occluder) joins the largest component of its
    class that comes within ``gap_m``; large components never join by proximity, so two
    chairs side by side stay two, and neither do components holding an ``anchored`` voxel
    (an object resting on a support)."""
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(free & (voxel_class >= 0))
    if len(idx) == 0:
        return comp
    n_comp = int(comp.max()) + 1
    size = np.bincount(comp[idx], minlength=n_comp)
    if anchored is not None:
        size[np.unique(comp[anchored])] = small_voxels  # never a fragment
    tree = cKDTree(points[idx])
    order = np.argsort(comp[idx], kind="stable")
    bounds = np.searchsorted(comp[idx][order], np.arange(n_comp + 1))
    target = np.arange(n_comp)
    for c in np.flatnonzero((size > 0) & (size < small_voxels)):
        members = idx[order[bounds[c] : bounds[c + 1]]]
        near = np.unique(np.concatenate(tree.query_ball_point(points[members], gap_m)))
        other = idx[near]
        other = other[(comp[other] != c) & (voxel_class[other] == voxel_class[members[0]])]
        if len(other):
            cand = np.unique(comp[other])
            target[c] = cand[np.argmax(size[cand])]
    # Follow chains (a fragment joined to a fragment joined to a body).
    for _ in range(8):
        target = target[target]
    return target[comp]


def _same_class_components(n, edges, seg, seg_class) -> np.ndarray:
    """(N,) component id per voxel over edges whose ends are in segments of one class."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    a, b = seg[edges[:, 0]], seg[edges[:, 1]]
    keep = (seg_class[a] == seg_class[b]) & (seg_class[a] >= 0)
    n_seg = len(seg_class)
    graph = coo_matrix((np.ones(int(keep.sum())), (a[keep], b[keep])), shape=(n_seg, n_seg))
    _, seg_comp = connected_components(graph, directed=False)
    return seg_comp[seg]


def _objects_from_groups(group, voxel_class, coords, probs, colors, vocab, vs, min_voxels):
    """Object records from voxel groups: each non-zero group one object, negative groups
    stuff (0 = none); largest first, so keys follow size within a class."""
    n = len(coords)
    voxel_object = np.zeros(n, dtype=np.int32)
    labelled = (voxel_class >= 0) & (group != 0)
    key = np.where(labelled, group, 0)
    keys, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    order = np.argsort(inverse, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(counts)])
    objects: list[SceneObject] = []
    per_class: Counter = Counter()
    for g in np.argsort(-counts, kind="stable"):
        if keys[g] == 0 or counts[g] < min_voxels:
            continue
        members = order[bounds[g] : bounds[g + 1]]
        cls = int(voxel_class[members[0]])
        name = vocab.names[cls]
        oid = len(objects) + 1
        voxel_object[members] = oid
        pts = coords[members].astype(np.float64) * vs
        objects.append(
            SceneObject(
                key=f"{name}:{per_class[name]}",
                object_id=oid,
                class_index=cls,
                class_name=name,
                stuff=bool(keys[g] < 0),
                n_voxels=len(members),
                bbox_min=pts.min(0),
                bbox_max=pts.max(0),
                centroid=pts.mean(0),
                mean_color=colors[members].mean(0),
                score=float(probs[members, cls].mean()),
            )
        )
        per_class[name] += 1
    voxel_class = np.where(voxel_object > 0, voxel_class, -1)
    return voxel_object, voxel_class.astype(np.int16), objects
