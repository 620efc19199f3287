"""Small objects resting on a support stay objects of their own."""

from __future__ import annotations

import numpy as np

from insitu.scene.objects import _resting_segments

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
    resting, cut = _resting_segments(seg, pts, nrm, colors, up, free, edges, small, tol=0.03)
    assert resting.tolist() == [False, True, False, False]
    a, b = seg[edges[:, 0]], seg[edges[:, 1]]
    cup_edges = (a == 1) ^ (b == 1)
    assert cup_edges.any() and np.array_equal(cut, cup_edges)


def test_a_piece_coloured_like_its_support_is_part_of_it():
    pts, nrm, seg, edges = _case()
    small = np.bincount(seg) < 31
    colors = np.full((len(seg), 3), 120, np.uint8)  # the "cup" is the table's colour: a knob
    up, free = np.array([0, 0, 1.0]), np.ones(len(seg), bool)
    resting, cut = _resting_segments(seg, pts, nrm, colors, up, free, edges, small, tol=0.03)
    assert not resting.any() and not cut.any()
