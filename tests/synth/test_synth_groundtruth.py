"""Ground-truth queries: surface samples and point labels."""

from __future__ import annotations

import numpy as np
import pytest

from insitu.errors import ShapeError
from insitu.synth import Box, Rect, Room, SceneObject, label_points, sample_surface
from insitu.synth.sdf import sdf


def _box_on_floor() -> Room:
    floor = SceneObject(1, "floor", (Rect((-2.0, 2.0, 0.0), (4.0, 0.0, 0.0), (0.0, -4.0, 0.0)),))
    box = SceneObject(10, "suitcase", (Box((0.0, 0.0, 0.5), (0.5, 0.5, 0.5)),))
    return Room((4.0, 4.0, 3.0), (floor,), (box,))


class TestSampleSurface:
    def test_points_lie_on_their_instance(self, room):
        pts, ids = sample_surface(room, 20000, np.random.default_rng(0))
        assert pts.shape == (20000, 3) and ids.shape == (20000,) and ids.dtype == np.int64
        agree = label_points(room, pts, max_dist_m=1e-6) == ids
        assert agree.mean() > 0.999
        for iid in np.unique(ids)[:8]:
            parts = room.object(int(iid)).world_parts
            d = np.min([np.abs(sdf(p, pts[ids == iid])) for p in parts], axis=0)
            assert d.max() < 1e-9

    def test_area_weighted(self):
        room = _box_on_floor()
        _, ids = sample_surface(room, 40000, np.random.default_rng(1), drop_contact=False)
        p_floor = 16.0 / (16.0 + 6.0)
        assert (ids == 1).mean() == pytest.approx(p_floor, abs=4 * np.sqrt(p_floor / 40000))

    def test_contact_surfaces_are_dropped(self):
        room = _box_on_floor()
        pts, ids = sample_surface(room, 40000, np.random.default_rng(2))
        assert not np.any((ids == 10) & (pts[:, 2] < 1e-9))  # the box's bottom
        under = (ids == 1) & np.all(np.abs(pts[:, :2]) < 0.5, axis=1)
        assert not under.any()  # floor under the box
        exposed = 16.0 - 1.0 + 5.0
        assert (ids == 10).mean() == pytest.approx(5.0 / exposed, abs=0.02)

    def test_deterministic_and_structure_switch(self, room):
        a = sample_surface(room, 500, np.random.default_rng(5))
        b = sample_surface(room, 500, np.random.default_rng(5))
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        _, ids = sample_surface(room, 500, np.random.default_rng(5), structure=False)
        assert ids.min() >= 10


class TestLabelPoints:
    def test_inside_near_and_far(self):
        room = _box_on_floor()
        pts = np.array(
            [
                [0.0, 0.0, 0.5],  # inside the box
                [0.53, 0.0, 0.5],  # 3 cm from its side
                [0.7, 0.0, 0.5],  # 20 cm away
                [1.5, 1.5, 0.02],  # 2 cm above the floor
                [1.5, 1.5, -0.3],
            ]
        )  # under the floor
        assert label_points(room, pts, max_dist_m=0.05).tolist() == [10, 10, 0, 1, 1]
        assert label_points(room, pts, max_dist_m=0.0).tolist() == [10, 0, 0, 0, 1]

    def test_shape_checked(self, room):
        with pytest.raises(ShapeError):
            label_points(room, np.zeros((3, 2)))
