"""Objects and search on a synthetic room with the oracle encoder: exact expectations."""

from __future__ import annotations

import numpy as np
import pytest

from insitu.evaluation.segmentation import segmentation_metrics
from insitu.query import SceneSearch
from insitu.scene.io import load_scene, save_scene


def test_every_gt_object_is_found(oracle_scene):
    m = segmentation_metrics(oracle_scene["scene"], oracle_scene["room"])
    assert m["gt_objects_seen"] >= 6
    # Objects of at least 50 surface voxels (about 0.05 m^2 at 3 cm): all found, IoU >= 0.7.
    low = {k: v for k, v in m["per_instance"].items() if v["gt_voxels"] >= 50 and v["iou"] < 0.7}
    assert not low, low


def test_object_records(oracle_scene):
    scene = oracle_scene["scene"]
    keys = [o.key for o in scene.objects]
    assert len(keys) == len(set(keys))
    for o in scene.objects:
        assert o.key.startswith(o.class_name + ":")
        assert np.all(o.bbox_min - 1e-9 <= o.centroid) and np.all(o.centroid <= o.bbox_max + 1e-9)
        assert (scene.voxel_object == o.object_id).sum() == o.n_voxels
        assert (scene.face_object == o.object_id).sum() >= 10
    stuff = [o.class_name for o in scene.objects if o.stuff]
    assert len(stuff) == len(set(stuff))  # one object per background class
    assert "floor" in stuff


def test_query_for_each_class_ranks_that_class_first(oracle_scene):
    scene = oracle_scene["scene"]
    search = SceneSearch(scene, oracle_scene["encoder"])
    classes = {o.class_name for o in scene.objects if not o.stuff}
    assert len(classes) >= 3
    for cls in classes:
        res = search(cls)
        assert res.objects[0].class_name == cls, (cls, [o.key for o in res.objects[:3]])
        assert cls not in res.negatives
        assert res.relevance.min() >= 0 and res.relevance.max() <= 1


def test_queries_do_not_accumulate(oracle_scene):
    search = SceneSearch(oracle_scene["scene"], oracle_scene["encoder"])
    a = search("chair")
    search("cup")
    b = search("chair")
    np.testing.assert_array_equal(a.relevance, b.relevance)
    assert a.negatives == b.negatives


def test_save_load_gives_identical_queries(oracle_scene, tmp_path):
    scene = oracle_scene["scene"]
    save_scene(scene, tmp_path / "s")
    back = load_scene(tmp_path / "s")
    assert [o.to_dict() for o in back.objects] == [o.to_dict() for o in scene.objects]
    enc = oracle_scene["encoder"]
    for text in ("chair", "table"):
        np.testing.assert_array_equal(
            SceneSearch(back, enc)(text).relevance, SceneSearch(scene, enc)(text).relevance
        )


def test_spilled_arrays_are_saved_once_and_a_changed_one_again(oracle_scene, tmp_path):
    # Processing writes the widest arrays before the object views and saves the rest after:
    # the version is the scene saved in one go, and an array replaced in between (a slice
    # of a spilled one here) is written as it now is.
    import dataclasses

    from insitu.scene.io import spill_arrays

    scene = dataclasses.replace(oracle_scene["scene"])  # the fixture's scene stays as it is
    save_scene(scene, tmp_path / "whole")
    spill_arrays(scene, tmp_path / "s", ("cell_features", "voxel_probs"))
    assert isinstance(scene.cell_features, np.memmap) and not scene.cell_features.flags.writeable
    before = (tmp_path / "s" / "cell_features.npy").stat().st_mtime_ns
    save_scene(scene, tmp_path / "s")
    assert (tmp_path / "s" / "cell_features.npy").stat().st_mtime_ns == before
    for name in ("cell_features", "voxel_cell", "vertex_cell", "voxel_probs", "voxel_class"):
        np.testing.assert_array_equal(
            np.load(tmp_path / "s" / f"{name}.npy"), np.load(tmp_path / "whole" / f"{name}.npy")
        )
    scene.voxel_probs = scene.voxel_probs[:3]
    save_scene(scene, tmp_path / "s")
    assert np.load(tmp_path / "s" / "voxel_probs.npy").shape[0] == 3
    with pytest.raises(ValueError, match="not one of"):
        spill_arrays(scene, tmp_path / "s", ("mesh",))


def test_released_pages_of_a_stored_array_read_back_the_same(tmp_path):
    from insitu.memory import release_mapped_pages

    a = np.arange(3 * 4096, dtype=np.float32).reshape(-1, 8)
    np.save(tmp_path / "a.npy", a)
    mapped = np.load(tmp_path / "a.npy", mmap_mode="r")
    assert mapped.sum() == a.sum()
    assert release_mapped_pages(mapped) is True
    np.testing.assert_array_equal(mapped, a)
    assert release_mapped_pages(a) is False  # in memory: nothing to hand back
    writable = np.load(tmp_path / "a.npy", mmap_mode="c")
    writable[0] = -1
    assert release_mapped_pages(writable) is False  # its private pages would be lost
    assert writable[0, 0] == -1


def test_object_mesh_export(oracle_scene, tmp_path):
    scene = oracle_scene["scene"]
    obj = next(o for o in scene.objects if not o.stuff)
    m = scene.object_mesh(obj.key)
    assert m.n_faces == int((scene.face_object == obj.object_id).sum())
    m.save(tmp_path / "o.glb")
    assert np.all(m.vertices >= obj.bbox_min - 2 * scene.voxel_size_m)


def test_evaluation_reports_segmentation_and_query(oracle_scene, tmp_path):
    from insitu.evaluation import evaluate

    save_scene(oracle_scene["scene"], tmp_path / "s")
    report = evaluate(oracle_scene["capture"], tmp_path / "s", encoder=oracle_scene["encoder"])
    seg, q = report.sections["segmentation"], report.sections["query"]
    assert seg["available"] and seg["mean_iou"] > 0.7
    assert q["available"] and q["top1_accuracy"] == 1.0 and q["mean_precision@top"] > 0.8
    assert report.sections["reconstruction"]["accuracy_mm"] < 30


def test_evaluation_of_reidentification(oracle_scene, tmp_path):
    from conftest import VOXEL
    from insitu.capture import open_capture
    from insitu.evaluation import evaluate
    from insitu.fusion import FusionConfig
    from insitu.models import ZeroShotSegmenter
    from insitu.pipeline import process_frames
    from insitu.synth import make_day2, write_capture
    from insitu.synth.oracle import OracleEncoder

    room2, changes = make_day2(oracle_scene["room"], 12, n_moved=1, n_removed=1, n_added=1)
    cap2 = write_capture(
        room2, tmp_path / "day2", n_frames=24, width=240, height=180, seed=12, changes=changes
    )
    # Oracle features depend only on class names and instance ids: day 1's scene is reused.
    enc2 = OracleEncoder(cap2, dim=32, cell_px=2)
    segmenter = ZeroShotSegmenter(enc2, oracle_scene["segmenter"].vocabulary)
    day2, _, _ = process_frames(
        open_capture(cap2), enc2, segmenter, fusion=FusionConfig(voxel_size_m=VOXEL), progress=False
    )
    save_scene(oracle_scene["scene"], tmp_path / "s1")
    save_scene(day2, tmp_path / "s2")
    rep = evaluate(
        oracle_scene["capture"],
        tmp_path / "s1",
        encoder=enc2,
        day2_capture=cap2,
        day2_scene_dir=tmp_path / "s2",
    )
    reid = rep.sections["reidentification"]
    assert reid["available"], reid
    assert reid["remembered"] >= 4
    # The per-state F1 >= 0.9 targets are asserted in tests/learn; here the report's plumbing.
    for state in ("unchanged", "moved", "missing", "new"):
        f1 = reid[f"{state}_f1"]
        assert f1 is None or 0.0 <= f1 <= 1.0, reid
        assert "tp" in reid[f"{state}_counts"], reid
    assert reid["unchanged_f1"] >= 0.8, reid
    assert "unchanged_f1" in rep.table()
