"""Written captures: 7-Scenes layout, exact round trip through open_capture, determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from insitu.capture import open_capture
from insitu.errors import ConfigError
from insitu.synth import (
    Camera,
    SensorEffects,
    load_ground_truth,
    make_day2,
    orbit_trajectory,
    render_capture,
    write_capture,
)

KW = {"n_frames": 4, "width": 64, "height": 48, "seed": 3}


@pytest.fixture(autouse=True)
def _same_as_fixture(capture_kw):
    assert capture_kw == KW


def _rendered(room, effects=None, seed=KW["seed"]):
    cam = Camera.from_fov(KW["width"], KW["height"])
    traj = orbit_trajectory(room, KW["n_frames"])
    return list(render_capture(room, traj, cam, effects, seed=seed))


class TestWriteCapture:
    def test_layout(self, capture):
        names = {p.name for p in capture.iterdir()}
        assert {"camera-intrinsics.txt", "ground_truth.json"} <= names
        for k in range(KW["n_frames"]):
            for ext in ("color.png", "depth.png", "pose.txt", "instance.png", "class.png"):
                assert f"frame-{k:06d}.{ext}" in names
        for ext in ("depth", "instance", "class"):
            img = Image.open(capture / f"frame-000000.{ext}.png")
            assert np.asarray(img).dtype == np.uint16

    def test_round_trip_through_open_capture(self, room, capture):
        reader = open_capture(capture)
        assert reader.format_name == "7scenes" and len(reader) == KW["n_frames"]
        for frame, ref in zip(reader, _rendered(room), strict=True):
            assert np.array_equal(frame.rgb, ref.rgb)
            assert np.abs(frame.depth - ref.depth).max() <= 0.0005 + 1e-6  # to the mm
            assert np.array_equal(frame.T_world_cam, ref.T_world_cam)  # bit for bit
            np.testing.assert_allclose(frame.K_depth, ref.K)
            stem = capture / f"frame-{frame.index:06d}"
            assert np.array_equal(np.asarray(Image.open(f"{stem}.instance.png")), ref.instance)
            assert np.array_equal(np.asarray(Image.open(f"{stem}.class.png")), ref.class_id)

    def test_ground_truth_file(self, room, capture):
        gt = load_ground_truth(capture)
        assert gt.room == room and gt.changes is None
        assert gt.classes[0] == "none" and gt.classes[1] == "floor"
        raw = json.loads((capture / "ground_truth.json").read_text())
        assert raw["generator"]["room_seed"] == 5 and raw["generator"]["render_seed"] == 3
        rec = {o["instance_id"]: o for o in raw["room"]["objects"]}
        for o in room.objects:
            r = rec[o.instance_id]
            assert r["class_name"] == o.class_name and r["class_id"] == o.class_id
            np.testing.assert_allclose([r["aabb_min_m"], r["aabb_max_m"]], o.bounds())
            np.testing.assert_allclose(r["centroid_m"], o.centroid())
            assert len(r["primitives"]) == len(o.parts)
        np.testing.assert_array_equal(gt.T_world_cam_true, orbit_trajectory(room, 4))

    def test_byte_identical_for_the_same_seed(self, room, capture, tmp_path):
        again = write_capture(room, tmp_path / "again", **KW)
        for p in capture.iterdir():
            assert (again / p.name).read_bytes() == p.read_bytes(), p.name

    def test_day2_changes_are_stored(self, room, tmp_path):
        day2, changes = make_day2(room, 1, n_moved=1, n_removed=1, n_added=1)
        out = write_capture(day2, tmp_path / "d2", n_frames=1, width=16, height=12, changes=changes)
        gt = load_ground_truth(out)
        assert gt.changes == changes and gt.room == day2

    def test_refuses_a_non_empty_folder(self, room, capture):
        with pytest.raises(ConfigError):
            write_capture(room, capture, n_frames=1)


class TestEffects:
    def test_effects_change_depth_but_not_labels_or_written_pose(self, room):
        clean = _rendered(room)
        fx = SensorEffects.realistic()
        noisy = _rendered(room, fx)
        again = _rendered(room, fx)
        other = _rendered(room, fx, seed=99)
        for c, n, a, o in zip(clean, noisy, again, other, strict=True):
            assert np.array_equal(n.depth, a.depth) and np.array_equal(n.rgb, a.rgb)
            assert not np.array_equal(n.depth, o.depth)
            assert np.array_equal(n.T_world_cam, c.T_world_cam)
            assert not np.array_equal(n.T_world_cam_true, n.T_world_cam)
            assert (n.depth == 0).sum() > (c.depth == 0).sum()
        assert fx.enabled and not SensorEffects().enabled

    def test_noise_grows_with_distance(self, room):
        cam = Camera.from_fov(64, 48)
        traj = orbit_trajectory(room, 1)
        fx = SensorEffects(depth_noise_k=0.01)
        (c,) = render_capture(room, traj, cam)
        (n,) = render_capture(room, traj, cam, fx)
        err, z = (n.depth - c.depth)[c.depth > 0], c.depth[c.depth > 0]
        near, far = z < np.median(z), z >= np.median(z)
        assert np.std(err[far] / z[far] ** 2) == pytest.approx(0.01, rel=0.2)
        assert np.std(err[far]) > np.std(err[near])

    def test_grazing_pixels_lose_depth(self, room):
        cam = Camera.from_fov(64, 48)
        traj = orbit_trajectory(room, 1)
        (c,) = render_capture(room, traj, cam)
        (g,) = render_capture(room, traj, cam, SensorEffects(max_incidence_deg=60.0))
        lost = (c.depth > 0) & (g.depth == 0)
        assert 0 < lost.sum() < (c.depth > 0).sum()
        assert np.array_equal(g.depth[g.depth > 0], c.depth[g.depth > 0])

    @pytest.mark.parametrize(
        "kw",
        [
            {"depth_noise_k": -1},
            {"dropout_prob": 2},
            {"max_incidence_deg": 0},
            {"depth_range_m": (2, 1)},
        ],
    )
    def test_bad_values(self, kw):
        with pytest.raises(ConfigError):
            SensorEffects(**kw)
