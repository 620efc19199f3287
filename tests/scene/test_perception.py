"""Geometry-first perception: structure planes, segments, calibration, vertex transfer, views."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from insitu.capture import open_capture
from insitu.evaluation.segmentation import segmentation_metrics, voxel_instances
from insitu.pipeline import scene_from_volume
from insitu.scene import calibrate as cal
from insitu.scene.appearance import AppearanceConfig, select_views
from insitu.scene.build import SceneConfig
from insitu.scene.geometry import surface_normals, up_direction, voxel_edges
from insitu.scene.segment import felzenszwalb
from insitu.scene.structure import CEILING, FLOOR, NONE, WALL, find_structure


def test_up_direction_follows_the_floor_not_the_hand():
    rng = np.random.default_rng(0)
    up = np.array([0.0, 0.0, 1.0])
    floor = np.tile(up, (500, 1)) + rng.normal(0, 0.02, (500, 3))
    walls = np.c_[rng.normal(0, 1, (800, 2)), rng.normal(0, 0.02, 800)]
    n = np.concatenate([floor, walls])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    # A device held 20 degrees off upright: the prior is off, the estimate is not.
    tilt = np.radians(20)
    hint = -np.array([np.sin(tilt), 0.0, np.cos(tilt)]) * 100
    est = up_direction(n, hint)
    assert np.degrees(np.arccos(est @ up)) < 2.0


def test_voxel_edges_are_the_26_neighbourhood():
    coords = np.array(list(np.ndindex(3, 3, 3)))
    e = voxel_edges(coords)
    # Each pair once; the centre voxel touches all 26 others.
    assert len({tuple(sorted(p)) for p in e.tolist()}) == len(e)
    centre = int(np.flatnonzero((coords == 1).all(1))[0])
    assert int(((e == centre).any(1)).sum()) == 26


def test_felzenszwalb_splits_at_the_heavy_edge():
    # A chain 0-1-2-3-4-5 with one heavy edge in the middle: two segments.
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5]])
    w = np.array([0.01, 0.01, 5.0, 0.01, 0.01])
    seg = felzenszwalb(6, edges, w, k=0.5, min_size=1)
    assert seg[0] == seg[1] == seg[2] and seg[3] == seg[4] == seg[5] and seg[0] != seg[3]


def test_calibration_removes_a_hub_class():
    # Class 0 is a hub: it gets 0.6 of every row. Class 1 and 2 carry the real signal.
    rng = np.random.default_rng(0)
    truth = rng.integers(1, 3, 400)
    p = np.full((400, 3), 0.1)
    p[:, 0] = 0.6
    p[np.arange(400), truth] += 0.2
    p /= p.sum(1, keepdims=True)
    assert (p.argmax(1) == 0).all()
    q = cal.calibrate(p, cal.class_prior(p))
    assert (q.argmax(1) == truth).all()
    np.testing.assert_allclose(q.sum(1), 1, atol=1e-6)
    # Flat evidence stays unlabelled.
    flat = cal.calibrate(np.full((5, 3), 1 / 3), np.full(3, 1 / 3))
    assert (cal.confident_class(flat, min_ratio=1.5) == -1).all()


def test_structure_of_the_synthetic_room(oracle_scene):
    scene, vol, room = oracle_scene["scene"], oracle_scene["volume"], oracle_scene["room"]
    coords = np.asarray(scene.voxel_coords)
    normals = surface_normals(vol, coords)
    assert (np.linalg.norm(normals, axis=1) > 0.99).mean() > 0.99
    up = up_direction(normals, vol.view_down_sum)
    assert np.degrees(np.arccos(up @ [0, 0, 1.0])) < 2.0
    camera = vol.view_origin_sum / vol.frames_integrated
    s = find_structure(
        coords * scene.voxel_size_m,
        normals,
        up,
        voxel_size_m=scene.voxel_size_m,
        camera_centre=camera,
    )
    inst = voxel_instances(scene, room)
    kind = {o.instance_id: o.class_name for o in room.all_objects()}
    gt = np.array([kind.get(int(i), "") for i in inst])
    for role, name in ((FLOOR, "floor"), (WALL, "wall")):
        found = s.role == role
        assert (gt[found] == name).mean() > 0.97, name  # precision
        assert found[gt == name].mean() > 0.8, name  # recall
    things = np.isin(inst, [o.instance_id for o in room.objects])
    assert (s.role[things] == NONE).mean() > 0.95
    assert not (s.role == CEILING).any() or (gt[s.role == CEILING] == "ceiling").mean() > 0.97


def _sheet(x0, y_range, z_range, vs, normal, rng, noise=0.0):
    """Points of a vertical sheet at x = x0 (plus ``noise`` in x) with a given normal."""
    y, z = np.meshgrid(np.arange(*y_range, vs), np.arange(*z_range, vs), indexing="ij")
    x = x0 + rng.normal(0, noise, y.size) if noise else np.full(y.size, x0)
    pts = np.c_[x, y.ravel(), z.ravel()]
    return pts, np.tile(normal, (len(pts), 1))


def test_furniture_standing_against_a_wall_is_not_a_wall():
    """A row of tall cabinet fronts 30 cm in front of a wall is a vertical plane as tall as
    a wall; the room's walls are its outermost planes, so only the wall behind is wall. A
    wall that bends halfway, fitted as two planes, stays wall, and so does the facing wall
    4 m off (a plane parallel to it, but far beyond any furniture's depth)."""
    rng = np.random.default_rng(0)
    vs, up, into_room = 0.04, np.array([0, 0, 1.0]), np.array([1.0, 0, 0])
    wall, wn = _sheet(0.0, (0, 5), (0, 2.6), vs, into_room, rng, noise=0.01)
    # The wall bends by 5 degrees halfway (a drifting scan): two fits that cross.
    bend = np.radians(5.0)
    far = wall[:, 1] > 2.5
    wall[far, 0] += (wall[far, 1] - 2.5) * np.tan(bend)
    wn[far] = [np.cos(bend), -np.sin(bend), 0.0]
    front, fn = _sheet(0.3, (0.5, 2.5), (0.1, 2.3), vs, into_room, rng)
    other, on = _sheet(4.0, (0, 5), (0, 2.6), vs, -into_room, rng)  # the facing wall
    fx, fy = np.meshgrid(np.arange(0, 4, vs), np.arange(0, 5, vs), indexing="ij")
    floor = np.c_[fx.ravel(), fy.ravel(), np.zeros(fx.size)]
    pts = np.concatenate([wall, front, other, floor])
    nrm = np.concatenate([wn, fn, on, np.tile(up, (len(floor), 1))])
    part = np.repeat([0, 1, 2, 3], [len(wall), len(front), len(other), len(floor)])
    s = find_structure(pts, nrm, up, voxel_size_m=vs, camera_centre=np.array([2.0, 2.5, 1.5]))
    assert (s.role[part == 1] == NONE).mean() > 0.95  # the fronts: furniture
    assert (s.role[part == 0] == WALL).mean() > 0.9  # the wall behind them
    assert (s.role[part == 2] == WALL).mean() > 0.9  # 4 m off: a wall, not a front
    assert (s.role[part == 3] == FLOOR).mean() > 0.95
    walls = [p for p in s.planes if p.role == WALL]
    assert len(walls) >= 3  # the two halves of the bent wall and the facing one


def test_segments_beat_the_flood_fill_on_fragments(oracle_scene):
    """The oracle's features are exact, but a per-voxel argmax near object boundaries still
    makes fragments; geometry-first objects are whole."""
    scene, vol, room = oracle_scene["scene"], oracle_scene["volume"], oracle_scene["room"]
    flood = scene_from_volume(
        vol, scene.vocabulary, encoder_name=scene.encoder_name, config=SceneConfig(objects="flood")
    )
    seg_things = [o for o in scene.objects if not o.stuff]
    flood_things = [o for o in flood.objects if not o.stuff]
    # The paper's flood fill fragments even exact features; geometry-first objects do not.
    assert len(flood_things) > 2 * len(room.objects)
    assert len(seg_things) <= 2 * len(room.objects)
    m = segmentation_metrics(scene, room)
    assert m["mean_iou"] >= 0.9 and m["precision@0.5"] >= 0.8 and m["recall@0.5"] == 1.0, m


def test_every_vertex_near_the_surface_has_a_feature_and_a_class(oracle_scene):
    scene = oracle_scene["scene"]
    has_feature = scene.has_feature(scene.vertex_cell)
    labelled = np.asarray(scene.vertex_class) >= 0
    # A class without a feature was the old bug; every vertex has a surface voxel nearby.
    assert not (labelled & ~has_feature).any()
    assert has_feature.mean() > 0.995
    np.testing.assert_allclose(
        np.linalg.norm(np.asarray(scene.vertex_features_at(has_feature), np.float32), axis=1),
        1,
        atol=2e-3,
    )


def test_views_are_depth_tested(oracle_scene):
    scene = oracle_scene["scene"]
    frames = list(open_capture(oracle_scene["capture"]))
    cfg = AppearanceConfig()
    views = select_views(scene, frames, cfg)
    assert len(views) >= len([o for o in scene.objects if not o.stuff]) - 1
    # An occluder: the same frames with depth 0.3 m everywhere see nothing.
    blocked = [dataclasses.replace(f, depth=np.full_like(f.depth, 0.3)) for f in frames]
    assert select_views(scene, blocked, cfg) == {}
    for vs in views.values():
        assert 1 <= len(vs) <= cfg.views_per_object
        assert [v.score for v in vs] == sorted((v.score for v in vs), reverse=True)
        for v in vs:
            x0, y0, x1, y1 = v.box
            h, w = frames[v.frame].rgb.shape[:2]
            assert 0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h


def test_object_features_are_stored_and_searched(oracle_scene, tmp_path):
    from insitu.query import SceneSearch
    from insitu.scene.io import load_scene, save_scene

    scene = oracle_scene["scene"]
    assert scene.object_features is not None
    assert scene.object_features.shape == (len(scene.objects) + 1, scene.feature_dim)
    viewed = [
        o
        for o in scene.objects
        if not o.stuff and np.abs(scene.object_features[o.object_id]).sum() > 0
    ]
    assert len(viewed) >= len([o for o in scene.objects if not o.stuff]) - 1
    save_scene(scene, tmp_path / "s")
    back = load_scene(tmp_path / "s")
    np.testing.assert_array_equal(back.object_features, scene.object_features)
    np.testing.assert_allclose(back.up, scene.up, atol=1e-6)
    res = SceneSearch(back, oracle_scene["encoder"])(viewed[0].class_name)
    assert res.objects[0].class_name == viewed[0].class_name


@pytest.mark.parametrize("objects", ["segments", "flood"])
def test_scene_config_objects_option(objects):
    assert SceneConfig(objects=objects).objects == objects


def test_scene_config_rejects_unknown_objects_method():
    from insitu.errors import ConfigError

    with pytest.raises(ConfigError, match="objects must be"):
        SceneConfig(objects="argmax")


def test_frame_sample_is_even_and_bounded():
    from insitu.pipeline import FrameSample

    sample = FrameSample(60)
    for i in range(1000):
        sample.add(i)  # any item stands in for a frame
    kept = sample.frames
    assert 30 <= len(kept) <= 60
    gaps = np.diff(kept)
    assert kept[0] == 0 and gaps.min() == gaps.max()  # evenly spread
    assert kept[-1] >= 1000 - gaps[0]  # reaches the end of the stream


def test_releasing_the_volume_builds_the_same_scene(oracle_scene):
    # What processing does when the volume is not kept: the scene reads the surface's
    # features and classes, frees the volume's rows, then the rest of the volume once the
    # mesh is extracted, and is the same scene.
    from insitu.capture import open_capture
    from insitu.errors import InsituError
    from insitu.scene.build import build_scene

    vol = oracle_scene["volume"].to("cpu")  # a copy: the fixture's volume stays whole
    vocab = oracle_scene["segmenter"].vocabulary
    kept = build_scene(vol, vocab, encoder_name="oracle")
    released = build_scene(vol, vocab, encoder_name="oracle", release_volume=True)
    for name in (
        "voxel_coords",
        "cell_features",
        "voxel_cell",
        "voxel_probs",
        "vertex_cell",
        "vertex_class",
        "vertex_object",
        "face_object",
        "voxel_object",
        "voxel_class",
    ):
        np.testing.assert_array_equal(getattr(released, name), getattr(kept, name), err_msg=name)
    np.testing.assert_array_equal(released.mesh.vertices, kept.mesh.vertices)
    np.testing.assert_array_equal(released.mesh.faces, kept.mesh.faces)
    assert [(o.label, o.n_voxels) for o in released.objects] == [
        (o.label, o.n_voxels) for o in kept.objects
    ]
    assert vol.channels["feature"].n_rows == 0 and vol.channels["semantic"].n_rows == 0
    assert vol.n_blocks == 0 and vol.nbytes() == 0
    with pytest.raises(InsituError, match="released"):
        vol.to_arrays()
    frame = open_capture(oracle_scene["capture"]).frame(0)
    with pytest.raises(InsituError, match="released"):
        vol.integrate(frame)
