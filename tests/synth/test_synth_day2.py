"""Day-2 variants: the change records agree with the two rooms."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from insitu.errors import ConfigError
from insitu.synth import make_day2, make_room
from insitu.synth.catalog import build
from insitu.synth.day2 import MIN_MOVE_M, MIN_TURN_DEG
from insitu.synth.layout import overlap
from insitu.synth.primitives import rot_z, yaw_symmetric


@pytest.fixture(scope="module")
def day12():
    room = make_room(21, n_objects=16)
    day2, changes = make_day2(room, 7, n_moved=3, n_removed=2, n_added=2)
    return room, day2, changes


class TestMakeDay2:
    def test_counts_and_ids(self, day12):
        room, day2, changes = day12
        states = [c.state for c in changes]
        assert states.count("moved") == 3 and states.count("removed") == 2
        assert states.count("added") == 2 and states.count("unchanged") == 16 - 5
        assert [c.instance_id for c in changes] == sorted(c.instance_id for c in changes)
        day1_ids = {o.instance_id for o in room.objects}
        day2_ids = {o.instance_id for o in day2.objects}
        for c in changes:
            assert (c.instance_id in day1_ids) == (c.state != "added")
            assert (c.instance_id in day2_ids) == (c.state != "removed")
        assert min(c.instance_id for c in changes if c.state == "added") > max(
            o.instance_id for o in room.all_objects()
        )
        assert day2.structure == room.structure and day2.size_m == room.size_m

    def test_records_match_the_rooms(self, day12):
        room, day2, changes = day12
        for c in changes:
            if c.state == "removed":
                o = room.object(c.instance_id)
                np.testing.assert_allclose(c.centroid_before, o.centroid())
                assert c.centroid_after is None
            elif c.state == "added":
                n = day2.object(c.instance_id)
                assert c.class_name == n.class_name and c.centroid_before is None
                np.testing.assert_allclose(c.centroid_after, n.centroid())
            elif c.state == "unchanged":
                assert room.object(c.instance_id) == day2.object(c.instance_id)
            else:
                o, n = room.object(c.instance_id), day2.object(c.instance_id)
                assert o.parts == n.parts and o.class_name == n.class_name == c.class_name
                np.testing.assert_allclose(np.add(o.position, c.displacement_m), n.position)
                moved = (
                    (o.centroid() - o.position) @ rot_z(np.radians(c.rotation_deg)).T
                    + o.position
                    + c.displacement_m
                )
                np.testing.assert_allclose(moved, n.centroid(), atol=1e-9)
                np.testing.assert_allclose(c.centroid_after, n.centroid())
                turned = abs(c.rotation_deg) >= MIN_TURN_DEG and not yaw_symmetric(o.parts)
                assert np.linalg.norm(c.displacement_m) >= MIN_MOVE_M or turned

    def test_nothing_overlaps_and_nothing_floats(self, day12):
        _, day2, _ = day12
        floor = [o for o in day2.objects if o.support_id == 0]
        for a, b in itertools.combinations(floor, 2):
            assert not overlap(a.footprint(), b.footprint(), 0.0)
        for o in day2.objects:
            if o.support_id:
                _, z = day2.object(o.support_id).top_footprint()
                assert o.position[2] == pytest.approx(z)

    def test_deterministic(self, day12):
        room, day2, changes = day12
        again = make_day2(room, 7, n_moved=3, n_removed=2, n_added=2)
        assert again == (day2, changes)
        assert make_day2(room, 8, n_moved=3, n_removed=2, n_added=2)[1] != changes

    def test_too_many_changes(self, day12):
        room, _, _ = day12
        with pytest.raises(ConfigError):
            make_day2(room, 0, n_moved=16, n_removed=1)
        with pytest.raises(ConfigError):
            make_day2(room, 0, n_moved=-1)


def test_only_objects_that_look_turned_are_moved_by_a_turn():
    rng = np.random.default_rng(0)
    symmetric = {c for c in ("cup", "bottle", "bowl", "vase", "potted plant", "chair", "teddy bear",
                             "cat", "tv", "book") if yaw_symmetric(build(c, rng).parts)}  # fmt: skip
    assert symmetric == {"cup", "bottle", "bowl", "vase", "potted plant"}


@pytest.mark.parametrize("seed", [7, 3, 21])
def test_a_symmetric_object_picked_to_move_is_carried_elsewhere(seed):
    """A bowl turned in place has the surface it had, so no scan can tell it moved: the demo's
    room (seed 7) once turned its bowl by 36 degrees and shifted it 2.6 cm and called it moved."""
    room = make_room(seed, n_objects=12)
    seen = 0
    for day in range(seed + 1, seed + 9):
        _, changes = make_day2(room, day, n_moved=2, n_removed=1, n_added=1)
        for c in changes:
            if c.state == "moved" and yaw_symmetric(room.object(c.instance_id).parts):
                seen += 1
                assert np.linalg.norm(c.displacement_m) >= MIN_MOVE_M, (day, c)
    assert seen
