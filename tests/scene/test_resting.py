"""Small objects resting on a support stay objects of their own."""

from __future__ import annotations

import numpy as np
import pytest

from insitu.scene.objects import _resting_segments, _split_protrusions, grid_steps

VS = 0.04


def _case():
    """A table top (segment 0, faces up at 0.72 m), a cup standing on it (1), a leg reaching
    below the top (2) and a scrap of the top itself (3), as voxel centres and normals."""
    pts, nrm, seg = [], [], []
    for i in range(12):
        for j in range(12):
            pts.append((i * VS, j * VS, 0.72))
            nrm.append((0, 0, 1))
            seg.append(3 if (i, j) == (0, 0) else 0)
    for k in range(1, 4):  # the cup: 3 voxels tall on (5, 5)
        for di, dj in ((0, 0), (1, 0), (0, 1), (1, 1)):
            pts.append(((5 + di) * VS, (5 + dj) * VS, 0.72 + k * VS))
            nrm.append((1, 0, 0))
            seg.append(1)
    for k in range(1, 6):  # the leg: below the top's corner
        pts.append((11 * VS, 11 * VS, 0.72 - k * VS))
        nrm.append((1, 0, 0))
        seg.append(2)
    pts, nrm, seg = np.array(pts), np.array(nrm, float), np.array(seg)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    a, b = np.nonzero(np.triu(d <= VS * np.sqrt(3) + 1e-9, 1))
    return pts, nrm, seg, np.stack([a, b], 1)


def test_a_cup_on_a_table_rests_on_it_and_the_legs_and_scraps_do_not():
    pts, nrm, seg, edges = _case()
    small = np.bincount(seg) < 31
    colors = np.where((seg == 1)[:, None], [200, 40, 40], [120, 90, 60]).astype(np.uint8)
    up, free = np.array([0, 0, 1.0]), np.ones(len(seg), bool)
    resting, cut = _resting_segments(
        seg, pts, nrm, colors, up, free, edges, small, tol=0.03, voxel_size_m=VS
    )
    assert resting.tolist() == [False, True, False, False]
    a, b = seg[edges[:, 0]], seg[edges[:, 1]]
    cup_edges = (a == 1) ^ (b == 1)
    assert cup_edges.any() and np.array_equal(cut, cup_edges)


def test_a_piece_coloured_like_its_support_is_part_of_it_at_its_edge_only():
    # The same colour everywhere: a piece amid the top (a wooden bowl on a wooden table) or
    # at its edge (a cup near it) is an object on it; a piece of that colour along the whole
    # rear edge (a chair's backrest on its seat) is part of the support.
    cells = {1: [(i, j, k) for i in (5, 6) for j in (5, 6) for k in (1, 2, 3)],
             2: [(i, 11, k) for i in range(12) for k in (1, 2)],
             3: [(0, j, k) for j in (4, 5) for k in (1, 2, 3)]}  # fmt: skip
    pts, nrm, seg, edges = _table_with(cells)
    small = np.bincount(seg) < 31
    assert small[1:].all()
    colors = np.full((len(seg), 3), 120, np.uint8)
    up, free = np.array([0, 0, 1.0]), np.ones(len(seg), bool)
    resting, cut = _resting_segments(
        seg, pts, nrm, colors, up, free, edges, small, tol=0.03, voxel_size_m=VS
    )
    assert resting.tolist() == [False, True, False, True]
    a, b = seg[edges[:, 0]], seg[edges[:, 1]]
    assert np.array_equal(cut, resting[a] != resting[b])


def test_a_large_piece_amid_a_support_rests_on_it_and_one_along_its_edge_does_not():
    # A book lying amid the table (larger than a small segment, one voxel above the top) is
    # an object on it; a long piece along the whole rear edge is the support's own.
    book = [(i, j, 1) for i in range(3, 9) for j in range(3, 9)]
    rim = [(i, 11, k) for i in range(12) for k in (1, 2, 3)]
    pts, nrm, seg, edges = _table_with({1: book, 2: rim})
    small = np.bincount(seg) < 31
    assert not small[1] and not small[2]
    colors = np.where((seg == 1)[:, None], [200, 200, 190], [120, 90, 60]).astype(np.uint8)
    up, free = np.array([0, 0, 1.0]), np.ones(len(seg), bool)
    resting, _ = _resting_segments(
        seg, pts, nrm, colors, up, free, edges, small, tol=0.03, voxel_size_m=VS
    )
    assert resting.tolist() == [False, True, False]


def test_a_table_top_with_a_noisy_rim_is_still_a_support():
    # Most of the top faces up; its rim's normals are tilted far enough that the mean normal
    # leaves the up-facing cone (as at coarse voxels): the cup on it still rests on it.
    pts, nrm, seg, edges = _table_with({1: [(5, 5, k) for k in (1, 2, 3)]})
    rim = (seg == 0) & ((pts[:, 0] < VS / 2) | (pts[:, 0] > 10.5 * VS) | (pts[:, 1] < VS / 2)
                        | (pts[:, 1] > 10.5 * VS))  # fmt: skip
    nrm = nrm.copy()
    nrm[rim] = [0.0, 0.6, 0.8]  # 37 degrees off up
    nrm[(seg == 0) & ~rim] = [0.0, 0.4, 0.92]  # 23 degrees: still facing up
    top = nrm[seg == 0] @ [0, 0, 1.0]
    assert top.mean() < np.cos(np.radians(25.0)) and (top > np.cos(np.radians(25.0))).mean() > 0.5
    small = np.bincount(seg) < 31
    colors = np.where((seg == 1)[:, None], [200, 40, 40], [120, 90, 60]).astype(np.uint8)
    up, free = np.array([0, 0, 1.0]), np.ones(len(seg), bool)
    resting, _ = _resting_segments(
        seg, pts, nrm, colors, up, free, edges, small, tol=0.03, voxel_size_m=VS
    )
    assert resting.tolist() == [False, True]


def _table_with(pieces):
    """A table top (segment 0, 12 x 12 voxels at 0.72 m) and ``pieces``: segment id -> voxel
    cells (i, j, k) above it (k >= 1), each piece a resting object's surface or part of one."""
    pts, seg = [], []
    for i in range(12):
        for j in range(12):
            pts.append((i * VS, j * VS, 0.72))
            seg.append(0)
    for s, cells in pieces.items():
        for i, j, k in cells:
            pts.append((i * VS, j * VS, 0.72 + k * VS))
            seg.append(s)
    pts, seg = np.array(pts), np.array(seg)
    nrm = np.where((seg == 0)[:, None], [0, 0, 1.0], [1.0, 0, 0])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    a, b = np.nonzero(np.triu(d <= VS * np.sqrt(3) + 1e-9, 1))
    return pts, nrm, seg, np.stack([a, b], 1)


def _cut_between(pieces, colours):
    pts, nrm, seg, edges = _table_with(pieces)
    colors = np.array([colours[s] for s in seg], np.uint8)
    small = np.bincount(seg) < 31
    up, free = np.array([0, 0, 1.0]), np.ones(len(seg), bool)
    resting, cut = _resting_segments(
        seg, pts, nrm, colors, up, free, edges, small, tol=0.03, voxel_size_m=VS
    )
    a, b = seg[edges[:, 0]], seg[edges[:, 1]]
    between = ((a == 1) & (b == 2)) | ((a == 2) & (b == 1))
    assert resting[1] and resting[2] and between.any()
    return cut[between]


def test_objects_side_by_side_on_a_table_stay_apart():
    # A bottle beside a bowl, touching it: both rest on the table, and an encoder that names
    # both "dining table" must not make them one object by name.
    bowl = [(i, j, 1) for i in range(3, 6) for j in range(3, 6)]
    bottle = [(6, j, k) for j in range(3, 5) for k in range(1, 5)]
    cut = _cut_between(
        {1: bowl, 2: bottle}, {0: (120, 90, 60), 1: (200, 200, 210), 2: (40, 90, 40)}
    )
    assert cut.all()


def test_pieces_of_one_object_stacked_on_a_table_stay_together():
    # A cup cut into two segments: its wall, and its inside within the wall's footprint.
    ring = [(i, j, k) for i in range(3, 7) for j in range(3, 7) for k in range(1, 3)
            if i in (3, 6) or j in (3, 6)]  # fmt: skip
    inside = [(i, j, 1) for i in range(4, 6) for j in range(4, 6)]
    cut = _cut_between(
        {1: ring, 2: inside}, {0: (120, 90, 60), 1: (230, 230, 230), 2: (60, 30, 10)}
    )
    assert not cut.any()


def test_a_flat_book_joined_to_the_table_top_is_split_off_and_the_top_kept_whole():
    # One segment (as the over-segmentation leaves it when the book's sides blend into the
    # table's colour): the table top, a book lying on it (its top two voxels up, its side
    # one), and a sheet of 4 voxels, too small to be a segment of its own.
    book = [(i, j, 2) for i in range(3, 8) for j in range(3, 8)]
    side = [(i, 2, 1) for i in range(3, 8)]
    sheet = [(10, 1, 2), (10, 2, 2), (9, 1, 2), (9, 2, 2)]
    pts, nrm, seg, edges = _table_with({0: book + side + sheet})
    nrm = np.where((pts[:, 2] > 0.72 + 1.5 * VS)[:, None], [0, 0, 1.0], nrm)
    top = np.isclose(pts[:, 2], 0.72)
    nrm[top] = [0, 0, 1.0]
    assert (seg == 0).all()
    free, up = np.ones(len(seg), bool), np.array([0, 0, 1.0])
    out = _split_protrusions(
        seg, pts, nrm, up, free, edges, tol=0.03, min_size=6, support_voxels=31
    )
    on_book = (pts[:, 2] > 0.72 + 0.5 * VS) & (pts[:, 0] < 8.5 * VS)  # its top and side
    assert len(np.unique(out[on_book])) == 1 and out[on_book][0] != 0
    assert (out[~on_book] == 0).all()  # the top and the small sheet
    # Nothing stands above a bare top: the segments are left as they are.
    pts, nrm, seg, edges = _table_with({})
    out = _split_protrusions(
        seg, pts, nrm, up, np.ones(len(seg), bool), edges, tol=0.03, min_size=6, support_voxels=31
    )
    assert np.array_equal(out, seg)


def test_a_step_of_exactly_the_tolerance_is_decided_by_the_grid_not_by_float_noise():
    # A cup whose segment took one voxel of the table's rim, one voxel below the top, at a
    # tolerance of one voxel: it rests on the table whether the fused top's level lies a hair
    # above or below its voxel centres (room 42's moved bottle joined its table over 0.04
    # mm), and so does a book one voxel thick.
    cup = [(i, j, k) for i in (5, 6) for j in (5, 6) for k in (1, 2, 3)] + [(5, 4, -1)]
    book = [(i, j, 1) for i in range(1, 4) for j in range(1, 4)]
    for hair in (-1e-5, 1e-5):
        pts, nrm, seg, edges = _table_with({1: cup, 2: book})
        pts[seg == 0, 2] += hair
        colors = np.where((seg > 0)[:, None], [200, 40, 40], [120, 90, 60]).astype(np.uint8)
        small = np.bincount(seg) < 31
        up, free = np.array([0, 0, 1.0]), np.ones(len(seg), bool)
        resting, _ = _resting_segments(
            seg, pts, nrm, colors, up, free, edges, small, tol=VS, voxel_size_m=VS
        )
        assert resting.tolist() == [False, True, True], hair


def test_grid_steps_keep_a_tolerance_off_the_voxel_steps():
    assert grid_steps(0.04, 0.04) == pytest.approx((0.06, 0.02))  # one step: within / past
    assert grid_steps(0.03, 0.02) == pytest.approx((0.03, 0.03))  # 1.5 voxels: as it is
    assert grid_steps(0.03, 0.01) == pytest.approx((0.035, 0.025))
    assert grid_steps(0.01, 0.04) == pytest.approx((0.02, 0.02))  # under a voxel
