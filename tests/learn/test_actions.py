"""User actions on a scene: merge, rename, remember, forget, and undo by replay."""

from __future__ import annotations

import json

import numpy as np
import pytest

from insitu.errors import ConfigError, NotFound
from insitu.learn.actions import (
    Personalization,
    check_action,
    merge_objects,
    normalize_action,
    rename,
    replay,
)
from insitu.models.vocabulary import Vocabulary
from insitu.scene.mesh import Mesh
from insitu.scene.scene import Scene, SceneObject, cells_of_rows

VS = 0.1


def tiny_scene() -> Scene:
    """Four objects on a line of voxels: wall:0 (stuff, ids 1), cup:0, cup:1, chair:0.

    Voxel x = 0..3 wall, 4..5 cup:0, 6..8 cup:1, 9 chair:0 (one vertex per voxel; faces
    join consecutive vertices of the same object)."""
    obj_of_voxel = np.array([1, 1, 1, 1, 2, 2, 3, 3, 3, 4], dtype=np.int32)
    n = len(obj_of_voxel)
    coords = np.stack([np.arange(n), np.zeros(n), np.zeros(n)], 1).astype(np.int32)
    names = ("wall", "cup", "chair")
    vocab = Vocabulary(names, (True, False, False))
    cls = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 2], dtype=np.int16)
    probs = np.eye(3, dtype=np.float16)[cls]
    color = np.full((n, 3), 100, np.uint8)
    color[6:9] = 200
    faces = np.array([[0, 1, 2], [1, 2, 3], [4, 5, 4], [6, 7, 8], [9, 9, 9]], dtype=np.int64)
    mesh = Mesh(coords.astype(np.float32) * VS, faces, color.copy())
    objects = []
    for oid, (key, c) in enumerate([("wall:0", 0), ("cup:0", 1), ("cup:1", 1), ("chair:0", 2)], 1):
        m = obj_of_voxel == oid
        pts = coords[m] * VS
        objects.append(
            SceneObject(
                key,
                oid,
                c,
                names[c],
                c == 0,
                int(m.sum()),
                pts.min(0),
                pts.max(0),
                pts.mean(0),
                color[m].mean(0),
                1.0,
            )
        )
    table, (voxel_cell, vertex_cell) = cells_of_rows(
        np.eye(n, 4, dtype=np.float16), np.eye(n, 4, dtype=np.float16)
    )
    return Scene(
        mesh=mesh,
        voxel_size_m=VS,
        voxel_coords=coords,
        cell_features=table,
        voxel_cell=voxel_cell,
        voxel_probs=probs,
        voxel_class=cls,
        voxel_object=obj_of_voxel,
        voxel_color=color,
        vertex_cell=vertex_cell,
        vertex_class=cls,
        vertex_object=obj_of_voxel.copy(),
        face_object=np.array([1, 1, 2, 3, 4], dtype=np.int32),
        objects=objects,
        vocabulary=vocab,
        encoder_name="test",
    )


class TestMerge:
    def test_arrays_and_records_update(self):
        sc = tiny_scene()
        out = merge_objects(sc, ["cup:1", "cup:0"], name="mugs")
        assert [o.key for o in out.objects] == ["wall:0", "cup:1", "chair:0"]
        assert [o.object_id for o in out.objects] == [1, 2, 3]
        np.testing.assert_array_equal(out.voxel_object, [1, 1, 1, 1, 2, 2, 2, 2, 2, 3])
        np.testing.assert_array_equal(out.vertex_object, [1, 1, 1, 1, 2, 2, 2, 2, 2, 3])
        np.testing.assert_array_equal(out.face_object, [1, 1, 2, 2, 3])
        m = out.object("cup:1")
        assert m.n_voxels == 5 and m.name == "mugs"
        np.testing.assert_allclose(m.centroid, [0.6, 0, 0])
        np.testing.assert_allclose(m.bbox_min, [0.4, 0, 0])
        np.testing.assert_allclose(m.bbox_max, [0.8, 0, 0])
        np.testing.assert_allclose(m.mean_color, [160, 160, 160])
        assert len(out.object_mesh("cup:1").faces) == 2

    def test_input_is_not_modified(self):
        sc = tiny_scene()
        before = sc.voxel_object.copy()
        merge_objects(sc, ["cup:0", "chair:0"])
        np.testing.assert_array_equal(sc.voxel_object, before)
        assert [o.key for o in sc.objects] == ["wall:0", "cup:0", "cup:1", "chair:0"]

    @pytest.mark.parametrize(
        ("keys", "error"),
        [(["cup:0"], ConfigError), (["cup:0", "cup:0"], ConfigError),
         (["cup:0", "wall:0"], ConfigError), (["cup:0", "sofa:9"], NotFound)],
    )  # fmt: skip
    def test_refuses(self, keys, error):
        with pytest.raises(error):
            merge_objects(tiny_scene(), keys)


class TestRename:
    def test_name_set_and_cleared_key_stable(self):
        sc = rename(tiny_scene(), "cup:0", "Joe's thermos")
        assert sc.object("cup:0").name == "Joe's thermos"
        assert sc.object("cup:0").label == "Joe's thermos"
        assert rename(sc, "cup:0", None).object("cup:0").name is None
        with pytest.raises(NotFound):
            rename(sc, "cup:7", "x")


LOG = (
    {"action": "merge", "keys": ["cup:0", "cup:1"]},
    {"action": "rename", "key": "cup:0", "name": "Joe's thermos"},
    {"action": "remember", "key": "chair:0"},
)


class TestReplay:
    LOG = LOG

    def test_personalization(self):
        sc, pers = replay(tiny_scene(), self.LOG)
        assert pers.keys == ["cup:0", "chair:0"]
        assert pers.tracked["cup:0"].name == "Joe's thermos"
        assert pers.tracked["chair:0"].label == "chair:0"
        assert pers.merged == {"cup:0": ["cup:1"]}
        assert sc.object("cup:0").n_voxels == 5
        assert [o.key for o in sc.objects] == ["wall:0", "cup:0", "chair:0"]
        back = Personalization.from_dict(json.loads(json.dumps(pers.to_dict())))
        assert back.to_dict() == pers.to_dict()

    def test_undo_is_replay_without_the_action(self):
        base = tiny_scene()
        for undone in range(len(self.LOG)):
            log = [dict(a, undone=(i == undone)) for i, a in enumerate(self.LOG)]
            sc, pers = replay(base, log)
            ref_sc, ref_pers = replay(base, [a for i, a in enumerate(self.LOG) if i != undone])
            assert pers.to_dict() == ref_pers.to_dict()
            assert [o.to_dict() for o in sc.objects] == [o.to_dict() for o in ref_sc.objects]
            np.testing.assert_array_equal(sc.voxel_object, ref_sc.voxel_object)
        sc, pers = replay(base, [dict(a, undone=True) for a in self.LOG])
        assert pers.keys == [] and [o.to_dict() for o in sc.objects] == [
            o.to_dict() for o in base.objects
        ]

    def test_forget_and_store_label_shapes(self):
        log = [
            {"action": "remember", "payload": {"keys": ["cup:0", "cup:1"]}, "undone": None},
            {"action": "forget", "payload": {"key": "cup:1"}, "undone": None},
            {"action": "forget", "payload": {"key": "cup:0"}, "undone": "2025-01-01"},
        ]
        _, pers = replay(tiny_scene(), log)
        assert pers.keys == ["cup:0"] and pers.forgotten == {"cup:1"}
        _, pers = replay(tiny_scene(), [*log, {"action": "remember", "key": "cup:1"}])
        assert pers.keys == ["cup:0", "cup:1"] and not pers.forgotten

    def test_merging_tracked_objects_retires_the_second_label(self):
        log = [
            {"action": "remember", "keys": ["cup:0", "cup:1"]},
            {"action": "merge", "keys": ["cup:1", "cup:0"]},
        ]
        _, pers = replay(tiny_scene(), log)
        assert pers.keys == ["cup:1"] and pers.tracked["cup:1"].label == "cup:1"
        assert pers.forgotten == {"cup:0"}

    def test_labels_carry_across_versions(self):
        log = [{"action": "remember", "key": "cup:1", "label": "v000/cup:0"}]
        _, pers = replay(tiny_scene(), log)
        assert pers.tracked["cup:1"].label == "v000/cup:0"
        with pytest.raises(ConfigError, match="already tracked"):
            replay(
                tiny_scene(), [*log, {"action": "remember", "key": "cup:0", "label": "v000/cup:0"}]
            )

    @pytest.mark.parametrize(
        "bad",
        [
            {"action": "paint", "key": "cup:0"},
            {"action": "rename"},
            {"action": "merge", "keys": "cup:0"},
        ],
    )
    def test_malformed(self, bad):
        with pytest.raises(ConfigError):
            replay(tiny_scene(), [bad])
        with pytest.raises(ConfigError):
            check_action(bad)

    def test_unknown_key(self):
        with pytest.raises(NotFound):
            replay(tiny_scene(), [{"action": "remember", "key": "sofa:0"}])

    def test_applicable_drops_dead_keys(self):
        from insitu.learn.actions import applicable

        log = [
            {"action": "merge", "keys": ["cup:0", "cup:1"]},
            {"action": "rename", "key": "cup:1", "name": "gone"},  # merged away
            {"action": "remember", "keys": ["cup:1", "chair:0", "sofa:3"]},
            {"action": "merge", "keys": ["cup:1", "chair:0"]},  # one live key left
        ]
        out = applicable(tiny_scene(), log)
        assert out == [
            {"action": "merge", "keys": ["cup:0", "cup:1"]},
            {"action": "remember", "keys": ["chair:0"]},
        ]
        _, pers = replay(tiny_scene(), out)
        assert pers.keys == ["cup:0", "chair:0"]

    def test_normalize(self):
        assert normalize_action({"action": "forget", "key": "a", "undone": True}) is None
        assert check_action({"action": "forget", "label": "v000/cup:0"})["label"] == "v000/cup:0"
