"""Matching remembered objects to a new version's objects: the rules of
:mod:`insitu.learn.matching` on small synthetic shapes."""

from __future__ import annotations

import numpy as np

from insitu.learn.evidence import _shape
from insitu.learn.matching import Matcher, assign, match_rounds

VS = 0.04


def _block(key, lo, size, colour, feature, rng):
    """A box of voxel centres (``lo``: its lowest corner in voxels, ``size`` voxels per axis)
    with one colour and one feature direction plus a little noise."""
    g = np.stack(np.meshgrid(*[np.arange(n) for n in size], indexing="ij"), -1).reshape(-1, 3)
    p = (g + np.asarray(lo)) * VS
    f = feature + 0.05 * rng.standard_normal((len(p), len(feature)))
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    c = np.clip(np.asarray(colour) + rng.integers(-8, 9, (len(p), 3)), 0, 255).astype(np.uint8)
    return _shape(key, p, f.astype(np.float16), c, VS)


def _union(key, *parts):
    return _shape(
        key,
        np.concatenate([x.points for x in parts]),
        np.concatenate([x.voxel_features for x in parts]),
        np.concatenate([x.voxel_colors for x in parts]),
        VS,
    )


def test_an_object_where_it_was_in_one_segment_with_its_neighbour_is_found():
    """The remembered object is one segment with a larger object beside it on the new day
    (or was remembered as a part of what the new day gives whole): the part of the segment
    on its old surface is the object, so it is found there."""
    rng = np.random.default_rng(0)
    dirs = np.linalg.qr(rng.standard_normal((16, 8)))[0].T  # orthonormal feature directions
    pot = _block("pot", (0, 0, 0), (4, 4, 5), (180, 90, 50), dirs[0], rng)
    others = [
        _block(f"o{i}", (20 * (i + 1), 0, 0), s, c, dirs[i + 2], rng)
        for i, (s, c) in enumerate(
            [((10, 6, 4), (40, 40, 200)), ((3, 3, 12), (230, 230, 230)), ((6, 6, 6), (20, 120, 20))]
        )
    ]
    # Day 2: the pot where it was, one segment with the leaves standing on it.
    leaves = _block("leaves", (-2, -2, 5), (8, 8, 8), (60, 200, 60), dirs[1], rng)
    plant = _union(
        "plant", _block("pot2", (0, 0, 0), (4, 4, 5), (180, 90, 50), dirs[0], rng), leaves
    )
    # Elsewhere, small scraps of nothing in particular.
    new = [
        plant,
        *[
            _block(f"scrap{i}", (10 * i, 30, 0), (2, 2, 2), (0, 0, 0), dirs[7], rng)
            for i in range(3)
        ],
    ]
    model = np.full((1, len(new)), 0.5)  # the model: far from everything, as for a weak encoder
    m = Matcher(
        [pot], new, refs=others, model_distance=model, model_scale=1.0,
        adjacency={x.key: set() for x in new}, radius_m=1.5 * VS, in_place_fraction=0.5,
        match_in_place=0.5, match_elsewhere=0.33, voxel_size_m=VS,
    )  # fmt: skip
    ev, near = m.evidence([0], [[x.key] for x in new])
    assert near[0, 0] and ev.combined[0, 0] > 0.5  # the whole plant is not the pot
    found = m.match()[0]
    assert found.matched == "plant" and found.in_place and found.evidence["combined"] < 0.5


def test_in_place_pairs_are_taken_first():
    """Two bowls alike to the encoder: A stayed, B moved. A is within the in-place bar of
    where it was, and also close to where B went; B is close to where A is. The least total
    would swap them (two moves for one); in place first, A stays and B moved."""
    # Columns: 0 = the object where A was, 1 = the object where B went.
    combined = np.array([[0.20, 0.13], [0.09, 0.21]])
    near = np.array([[True, False], [False, False]])
    # Weighed together, as one assignment, they swap.
    assert sorted(assign(combined, near, match_in_place=0.5, match_elsewhere=0.33)) == [
        (0, 1),
        (1, 0),
    ]
    pairs = match_rounds(combined, combined, near, 0.5, 0.33)
    assert sorted(pairs) == [(0, 0, False), (1, 1, False)]


def test_an_object_in_the_segment_of_another_where_both_were_shares_it():
    """A book that is one segment with the table it lies on: the table takes the segment
    whole, the book is found in it by the part on its old surface (shared)."""
    whole = np.array([[0.05, 0.60], [0.80, 0.90]])  # rows: table, book; columns: segments
    part = np.array([[0.05, 0.60], [0.30, 0.90]])
    near = np.array([[True, False], [True, False]])
    assert match_rounds(whole, part, near, 0.5, 0.33) == [(0, 0, False), (1, 0, True)]


def test_assignment_takes_as_many_pairs_within_their_bars_as_fit():
    """A row's cheapest column may be the only one another row can take: the assignment
    must not leave that row over its bar when both can be matched."""
    combined = np.array([[0.0, 0.327], [0.033, 0.35]])  # least total: (0, 0) and (1, 1)
    none = np.zeros((2, 2), bool)
    assert sorted(assign(combined, none, match_in_place=0.5, match_elsewhere=0.33)) == [
        (0, 1),
        (1, 0),
    ]


def test_a_moved_object_found_as_one_piece_gathers_its_fragments_round_by_round():
    """A chair turned by 70 degrees and moved, found as half its seat: the other half lies
    on the surface the first half's motion gives, its legs only on the one the whole seat
    gives. Settling takes both (one round would leave the legs to be reported new)."""
    from insitu.learn.matching import Match, settle

    vs = 0.03

    def plate(x, y, z):
        g = np.meshgrid(np.arange(*x), np.arange(*y), np.arange(*z), indexing="ij")
        return np.stack(g, -1).reshape(-1, 3)

    back, seat = plate((0, 14), (0, 2), (0, 16)), plate((0, 14), (2, 15), (7, 9))
    legs = np.concatenate([plate((0, 2), (13, 15), (0, 7)), plate((12, 14), (13, 15), (0, 7))])
    old = np.concatenate([back, seat, legs]) * vs
    th = np.radians(70.0)
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])

    def moved(g):  # onto the grid again, as a new scan's voxels are
        return np.round((g * vs) @ R.T / vs) * vs + [1.0, 0.4, 0.0]

    pieces = {
        "seat:0": moved(seat[seat[:, 1] < 8]),
        "seat:1": moved(seat[seat[:, 1] >= 8]),
        "legs:0": moved(legs),
    }
    match, placement = settle(
        Match("seat:0", [], False, {}), old, pieces, claimed={"seat:0"},
        centroid_old=old.mean(0), move_threshold_m=0.05, up=np.array([0.0, 0.0, 1.0]),
        voxel_size_m=vs, radius_m=1.5 * vs, fragment_fraction=0.5,
    )  # fmt: skip
    assert placement.state == "moved"
    assert sorted(match.parts) == ["legs:0", "seat:1"]


def test_things_put_on_a_remembered_table_are_not_fragments_of_it():
    """On a remembered table's old top, day 2 has a piece of the table itself (its corner),
    a place mat lying in the top's plane and a wooden book standing a voxel above it. All
    lie on its surface; the corner joins it, the book (its rise) never does, and the mat
    (unlike the table there) does not once colours are known."""
    from insitu.learn.matching import Match, settle

    g = np.stack(np.meshgrid(np.arange(20), np.arange(12), [0], indexing="ij"), -1).reshape(-1, 3)
    top = g * VS
    wood = np.tile([[120, 80, 40]], (len(top), 1)).astype(np.uint8)
    on_mat = (g[:, 0] < 6) & (g[:, 1] < 5)
    book = (g[(g[:, 0] >= 8) & (g[:, 0] < 12) & (g[:, 1] < 5)] + [0, 0, 1]) * VS
    corner = g[:, 0] >= 16
    pieces = {
        "table:0": top[~corner & ~on_mat], "mat:0": top[on_mat], "book:0": book,
        "table:1": top[corner],
    }  # fmt: skip
    colours = {
        "table:0": wood[~corner & ~on_mat],
        "mat:0": np.tile([[200, 200, 190]], (int(on_mat.sum()), 1)).astype(np.uint8),
        "book:0": wood[: len(book)],
        "table:1": wood[corner],
    }
    kw = dict(
        centroid_old=top.mean(0), move_threshold_m=0.05, up=np.array([0.0, 0.0, 1.0]),
        voxel_size_m=VS, radius_m=1.5 * VS, fragment_fraction=0.5,
    )  # fmt: skip
    start = Match("table:0", [], True, {})
    plain, _ = settle(start, top, pieces, claimed={"table:0"}, **kw)
    assert sorted(plain.parts) == ["mat:0", "table:1"]
    seen, placement = settle(
        start, top, pieces, claimed={"table:0"}, old_colors=wood, new_colors=colours, **kw
    )
    assert seen.parts == ["table:1"] and placement.state == "unchanged"
