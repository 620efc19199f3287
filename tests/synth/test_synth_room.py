"""Procedural rooms: determinism, counts, classes, placement without overlap."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from insitu.errors import ConfigError
from insitu.synth import CLASS_NAMES, label_points, make_room, orbit_trajectory
from insitu.synth.layout import clear_of_walkway, overlap, within
from insitu.synth.room import FIRST_OBJECT_ID


def _check_layout(room):
    Lx, Ly, H = room.size_m
    ids = [o.instance_id for o in room.all_objects()]
    assert len(set(ids)) == len(ids)
    assert sorted(o.instance_id for o in room.structure) == [1, 2, 3, 4, 5, 6]
    assert all(o.instance_id >= FIRST_OBJECT_ID for o in room.objects)
    floor = [o for o in room.objects if o.support_id == 0]
    for a, b in itertools.combinations(floor, 2):
        assert not overlap(a.footprint(), b.footprint(), 0.0), (a.instance_id, b.instance_id)
    for o in room.objects:
        assert o.class_name in CLASS_NAMES
        lo, hi = o.bounds()
        assert np.all(lo >= [-Lx / 2, -Ly / 2, -1e-9]) and np.all(hi <= [Lx / 2, Ly / 2, H])
        if o.support_id == 0:
            assert lo[2] == pytest.approx(0.0, abs=1e-9)
            assert clear_of_walkway(o.footprint(), room.walkway_m)
        else:
            table = room.object(o.support_id)
            top, z = table.top_footprint()
            assert table.class_name == "dining table"
            assert lo[2] == pytest.approx(z, abs=1e-9) and o.position[2] == pytest.approx(z)
            assert within(o.footprint(), top, 0.0)
    for a, b in itertools.combinations(room.objects, 2):
        if a.support_id and a.support_id == b.support_id:
            assert not overlap(a.footprint(), b.footprint(), 0.0)


class TestMakeRoom:
    def test_same_seed_same_room(self):
        assert make_room(11, n_objects=9) == make_room(11, n_objects=9)
        assert make_room(11, n_objects=9) != make_room(12, n_objects=9)

    @pytest.mark.parametrize(("seed", "n"), [(0, 5), (1, 12), (2, 30), (3, 30)])
    def test_counts_and_layout(self, seed, n):
        room = make_room(seed, n_objects=n)
        assert len(room.objects) == n
        assert [o.class_name for o in room.structure] == ["floor", "ceiling"] + ["wall"] * 4
        _check_layout(room)

    def test_given_size(self):
        room = make_room(4, n_objects=6, size_m=(5.0, 4.0, 2.6))
        assert room.size_m == (5.0, 4.0, 2.6)
        _check_layout(room)

    @pytest.mark.parametrize(
        "kw",
        [{"n_objects": -1}, {"n_objects": 41}, {"size_m": (1.0, 5.0, 2.5)}, {"size_m": (5.0, 5.0)}],
    )
    def test_bad_arguments(self, kw):
        with pytest.raises(ConfigError):
            make_room(0, **kw)

    def test_room_surfaces_close_the_room(self, room):
        Lx, Ly, H = room.size_m
        inside = np.array([[0.0, 0.0, 2.0]])
        probes = np.array(
            [
                [Lx / 2 + 0.1, 0, 1],
                [-Lx / 2 - 0.1, 0, 1],
                [0, Ly / 2 + 0.1, 1],
                [0, -Ly / 2 - 0.1, 1],
                [0, 0, -0.1],
                [0, 0, H + 0.1],
            ]
        )
        assert label_points(room, inside, max_dist_m=0.0).tolist() == [0]
        assert sorted(label_points(room, probes, max_dist_m=0.0).tolist()) == [1, 2, 3, 4, 5, 6]


class TestOrbit:
    def test_poses_are_rotations_looking_inwards_clear_of_objects(self, room):
        T = orbit_trajectory(room, 24)
        assert T.shape == (24, 4, 4)
        R = T[:, :3, :3]
        np.testing.assert_allclose(
            R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
        )
        np.testing.assert_allclose(np.linalg.det(R), 1.0)
        eye, forward = T[:, :3, 3], R[:, :, 2]
        assert np.all(np.einsum("ij,ij->i", forward[:, :2], -eye[:, :2]) > 0)  # towards middle
        assert np.all(forward[:, 2] < 0)  # looking down a little
        # no object within 30 cm of the camera (0 = nothing near)
        assert np.all(label_points(room, eye, max_dist_m=0.3) == 0)

    def test_bad_arguments(self, room):
        with pytest.raises(ConfigError):
            orbit_trajectory(room, 0)
        with pytest.raises(ConfigError):
            orbit_trajectory(room, 5, height_m=room.size_m[2] + 1)
