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
