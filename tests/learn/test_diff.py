"""Day 1 vs day 2: remembered objects unchanged / moved / missing, new objects, F1 >= 0.9."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from insitu.evaluation.reidentification import score_diff
from insitu.learn.diff import COLORS, diff_colors, diff_versions
from insitu.scene.mesh import Mesh


@pytest.fixture(scope="module")
def diff(days, trained):
    return diff_versions(days["taught"], days["scene2"], trained.model, days["pers"])


def _score(d, days, scene2=None):
    return score_diff(
        d, days["changes"], days["tracked"], scene2 or days["scene2"], days["room1"], days["room2"]
    )


def test_every_state_has_f1_at_least_0_9(diff, days):
    score = _score(diff, days)
    truth = score["gt_state"]
    assert {"unchanged", "moved", "missing"} <= set(truth.values()), truth
    for state in ("unchanged", "moved", "missing", "new"):
        assert score[state]["f1"] >= 0.9, (state, score[state], score["pred_state"])
    assert score["new"]["tp"] == 2


def test_moved_objects_have_the_right_displacement(diff, days):
    vs = days["scene1"].voxel_size_m
    errors = _score(diff, days)["displacement_error_m"]
    assert len(errors) == 2
    assert max(errors.values()) <= 2 * vs, errors
    truth = {c.instance_id: c for c in days["changes"]}
    for key, iid in days["tracked"].items():
        o = diff.object(key)
        if truth[iid].state == "moved":
            assert o.surface_distance_m > diff.move_threshold_m
            assert np.linalg.norm(o.displacement_m) > 0.1
        elif truth[iid].state == "unchanged":
            assert np.allclose(o.displacement_m, 0) and o.matched is not None


def test_missing_objects_keep_their_geometry(diff, days):
    view = diff_colors(diff, days["taught"], days["scene2"])
    assert view.vertex_colors.shape == (days["scene2"].mesh.n_vertices, 3)
    assert view.vertex_colors.dtype == np.uint8
    missing = diff.by_state("missing")
    assert [m["key"] for m in view.missing] == [o.key for o in missing]
    for m, o in zip(view.missing, missing, strict=True):
        ref = days["taught"].object_mesh(o.key)
        np.testing.assert_allclose(m["vertices"], ref.vertices, atol=1e-4)  # same frame
        assert len(m["faces"]) == len(ref.faces) >= 10
        assert m["color"] == COLORS["missing"]
    vo = days["scene2"].vertex_object
    ids = {o.key: o.object_id for o in days["scene2"].objects}
    for n in diff.new:
        assert (view.vertex_colors[vo == ids[n.key]] == COLORS["new"]).all()
    moved = diff.by_state("moved")[0]
    assert (view.vertex_colors[vo == ids[moved.matched]] == COLORS["moved"]).all()


def test_to_dict_is_json(diff):
    d = json.loads(json.dumps(diff.to_dict()))
    assert d["counts"] == diff.counts()
    assert d["registration"]["residual_m"] < 0.01
    assert {o["state"] for o in d["objects"]} <= {"unchanged", "moved", "missing"}


def _turned(scene, shift_vox=(7, -4, 2)):
    """The scene turned 90 degrees about z and shifted by whole voxels (stays on its grid)."""
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    t = np.array(shift_vox)
    vs = scene.voxel_size_m
    coords = (np.asarray(scene.voxel_coords) @ R.T + t).astype(np.int32)
    verts = (np.asarray(scene.mesh.vertices, np.float64) @ R.T + t * vs).astype(np.float32)
    objects = [dataclasses.replace(o, centroid=R @ o.centroid + t * vs) for o in scene.objects]
    mesh = Mesh(verts, scene.mesh.faces, scene.mesh.colors)
    return dataclasses.replace(scene, voxel_coords=coords, mesh=mesh, objects=objects)


def test_diff_registers_a_scan_in_another_frame(diff, days, trained):
    """The paper aligned its scans by hand; here day 2 arrives turned and shifted."""
    turned = _turned(days["scene2"])
    d2 = diff_versions(days["taught"], turned, trained.model, days["pers"])
    assert d2.registration.init != "identity"
    assert d2.registration.residual_m < 0.01
    assert {o.key: o.state for o in d2.objects} == {o.key: o.state for o in diff.objects}
    assert sorted(n.key for n in d2.new) == sorted(n.key for n in diff.new)
    for a, b in zip(diff.by_state("moved"), d2.by_state("moved"), strict=True):
        np.testing.assert_allclose(a.displacement_m, b.displacement_m, atol=0.03)


def test_missing_object_left_its_place_empty(diff):
    for o in diff.by_state("missing"):
        assert o.occupied_fraction is not None and o.occupied_fraction < 0.3, o


def test_unknown_object_on_old_surfaces_is_not_new(days, trained):
    """An object the model does not recognise but which sits where surfaces already were
    (here: day 1 itself, one untaught object given foreign features) is not new."""
    from insitu.learn.diff import DiffConfig
    from insitu.learn.reid import identify

    scene = days["taught"]
    pers, model = days["pers"], trained.model
    untaught = [o for o in scene.objects if not o.stuff and o.key not in pers.tracked]
    if untaught:
        target = max(untaught, key=lambda o: o.n_voxels)
    else:
        # Geometry-first objects leave no untaught fragment here: hold the smallest taught
        # object out of a quickly trained model instead.
        from insitu.learn.actions import Personalization
        from insitu.learn.train import TrainConfig, TrainingSource, train_model

        target = min((o for o in scene.objects if o.key in pers.tracked), key=lambda o: o.n_voxels)
        pers = Personalization({k: t for k, t in pers.tracked.items() if k != target.key})
        cfg = TrainConfig(
            seed=0, device="cpu", progress=False, graphs_per_class=32, cooldown_epochs=5
        )
        model = train_model(TrainingSource(scene, pers, "v000"), config=cfg).model
    assert target.n_voxels >= 3
    feats = np.array(scene.voxel_features, dtype=np.float32)
    rng = np.random.default_rng(0)
    v = rng.standard_normal(feats.shape[1])
    m = scene.voxel_object == target.object_id
    feats[m] = v / np.linalg.norm(v)
    changed = scene.with_voxel_features(feats.astype(np.float16))
    (ident,) = identify(model, changed, keys=[target.key])
    assert not ident.known
    # The untaught objects left after teaching are small fragments: count them as candidates,
    # so that only the old-surface rule tells the two configurations apart.
    strict = DiffConfig(min_new_voxels=target.n_voxels)
    d = diff_versions(scene, changed, model, pers, config=strict)
    assert target.key not in [n.key for n in d.new]
    assert {o.state for o in d.objects} == {"unchanged"}
    loose = DiffConfig(min_new_voxels=target.n_voxels, max_old_surface_fraction=1.0)
    d2 = diff_versions(scene, changed, model, pers, config=loose)
    assert target.key in [n.key for n in d2.new]


def test_a_state_with_nothing_to_count_has_no_f1():
    from insitu.evaluation.reidentification import pooled_prf, prf

    assert prf(0, 0, 0)["f1"] is None  # absent from truth and prediction: not a perfect score
    assert prf(0, 0, 2)["f1"] == 0.0 and prf(0, 0, 2)["precision"] is None
    assert prf(0, 3, 0)["f1"] == 0.0 and prf(0, 3, 0)["recall"] is None
    assert prf(2, 0, 0)["f1"] == 1.0
    rooms = [
        {s: prf(0, 0, 0) for s in ("unchanged", "moved", "missing", "new")},
        {**{s: prf(0, 0, 0) for s in ("unchanged", "moved", "new")}, "missing": prf(1, 1, 0)},
    ]
    pooled = pooled_prf(rooms)
    assert pooled["moved"]["f1"] is None
    assert pooled["missing"]["f1"] == prf(1, 1, 0)["f1"] == 2 / 3


def test_a_moved_object_the_encoder_sees_differently_is_moved(diff, days, trained):
    """At its new place an object's features can change (another context, other light):
    the encoder's cues then say "another object", but its old place is vacated and it stands
    where space was free, so it is moved, not missing plus a new object."""
    from insitu.learn.diff import DiffConfig

    truth = {c.instance_id: c for c in days["changes"]}
    moved = next(
        o for o in diff.by_state("moved") if truth[days["tracked"][o.key]].state == "moved"
    )
    scene = days["scene2"]
    feats = np.array(scene.voxel_features, dtype=np.float32)
    ids = [scene.object(k).object_id for k in [moved.matched, *moved.parts]]
    m = np.isin(scene.voxel_object, ids)
    v = np.random.default_rng(1).standard_normal(feats.shape[1])
    feats[m] = v / np.linalg.norm(v)
    changed = scene.with_voxel_features(feats.astype(np.float16))
    d = diff_versions(days["taught"], changed, trained.model, days["pers"])
    again = d.object(moved.key)
    assert again.state == "moved" and again.matched in [moved.matched, *moved.parts]
    assert not {moved.matched, *moved.parts} & {k for n in d.new for k in [n.key, *n.parts]}
    np.testing.assert_allclose(again.displacement_m, moved.displacement_m, atol=0.03)
    # Without the vacated-place evidence the same pair is too far apart to match.
    d0 = diff_versions(
        days["taught"], changed, trained.model, days["pers"], config=DiffConfig(match_relocated=0)
    )
    assert d0.object(moved.key).state == "missing"


def test_carried_merges_leave_stuff_pieces_out(diff, days):
    """A piece named by a stuff class can be found as part of an object, but stuff cannot be
    merged: the carried-over actions replay on the new version."""
    from insitu.learn.actions import replay

    scene = days["scene2"]
    found = next(o for o in diff.objects if o.matched)
    floor = next(o.key for o in scene.objects if o.stuff)
    other = next(
        o.key
        for o in scene.objects
        if not o.stuff
        and o.key not in {found.matched, *found.parts}
        and o.key not in {k for d in diff.objects if d.matched for k in [d.matched, *d.parts]}
    )
    objects = [
        dataclasses.replace(o, parts=[*o.parts, floor, other]) if o.key == found.key else o
        for o in diff.objects
    ]
    d = dataclasses.replace(diff, objects=objects, stuff=frozenset([floor]))
    actions = d.carry_forward(base="v000")
    merges = [a for a in actions if a["action"] == "merge"]
    mine = next(a for a in merges if a["keys"][0] == found.matched)
    assert floor not in mine["keys"] and other in mine["keys"]
    _, pers = replay(scene, actions)
    assert found.matched in pers.tracked
    # A match that is itself a stuff piece is remembered, not merged into.
    d2 = dataclasses.replace(diff, objects=objects, stuff=frozenset([found.matched]))
    assert not [
        a for a in d2.carry_forward() if a["action"] == "merge" and a["keys"][0] == found.matched
    ]
