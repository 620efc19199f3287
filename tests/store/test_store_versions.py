"""Versions: numbering, manifest, files, atomicity, deletion; object records."""

from __future__ import annotations

import json

import numpy as np
import pytest
from store_helpers import make_objects, write_version

from insitu.errors import ConfigError, NotFound
from insitu.store import Store


@pytest.fixture
def kitchen(store):
    store.create_space("kitchen")
    return store


def _visible(data_dir, space="kitchen"):
    """Entries of a space folder other than space.json and the (empty) staging folder."""
    folder = data_dir / space
    staged = list((folder / ".staging").iterdir()) if (folder / ".staging").exists() else []
    return sorted(
        p.name for p in folder.iterdir() if p.name not in ("space.json", ".staging")
    ), staged


class TestNumbering:
    def test_in_capture_order(self, kitchen, data_dir):
        names = [write_version(kitchen, "kitchen", capture_name=f"scan{i}").name for i in range(3)]
        assert names == ["v000", "v001", "v002"]
        listed = kitchen.list_versions("kitchen")
        assert [(v.name, v.index, v.capture_name) for v in listed] == [
            ("v000", 0, "scan0"),
            ("v001", 1, "scan1"),
            ("v002", 2, "scan2"),
        ]
        assert all(v.path == data_dir / "kitchen" / v.name for v in listed)
        assert kitchen.get_space("kitchen").n_versions == 3

    def test_numbers_are_not_reused(self, kitchen):
        for _ in range(3):
            write_version(kitchen, "kitchen")
        kitchen.delete_version("kitchen", "v002")
        assert write_version(kitchen, "kitchen").name == "v003"

    def test_get_version(self, kitchen):
        for i in range(3):
            write_version(kitchen, "kitchen", capture_name=f"scan{i}")
        assert kitchen.get_version("kitchen", "v001").capture_name == "scan1"
        assert kitchen.get_version("kitchen", 1).capture_name == "scan1"
        assert kitchen.get_version("kitchen", np.int64(1)).capture_name == "scan1"
        assert kitchen.get_version("kitchen", "latest").name == "v002"
        with pytest.raises(NotFound, match=r"no version 7 \(versions: v000, v001, v002\)"):
            kitchen.get_version("kitchen", 7)
        for bad in ("x1", "v", -1, 1.0, True, "v\uff11"):
            with pytest.raises(ConfigError):
                kitchen.get_version("kitchen", bad)

    def test_latest_of_empty_space(self, kitchen):
        with pytest.raises(NotFound, match="versions: none"):
            kitchen.get_version("kitchen", "latest")

    def test_unknown_space(self, store):
        with pytest.raises(NotFound):
            with store.new_version("nowhere"):
                pass


class TestContents:
    def test_manifest_and_files(self, kitchen):
        v = write_version(kitchen, "kitchen", capture_name="scan-1", n_objects=3)
        on_disk = json.loads((v.path / "manifest.json").read_text())
        assert on_disk == v.manifest
        assert v.manifest["format"] == "insitu-version"
        assert (v.manifest["space"], v.manifest["version"], v.manifest["index"]) == (
            "kitchen",
            "v000",
            0,
        )
        assert v.manifest["capture_name"] == "scan-1"
        assert v.manifest["software"].startswith("insitu ")
        assert v.manifest["encoder"] == "fake"
        assert v.manifest["voxel_size_m"] == pytest.approx(0.04)
        assert v.manifest["vocabulary"] == ["chair", "table"]
        assert sorted(v.manifest["files"]) == ["mesh.ply", "objects.json", "vertex_features.npy"]
        assert v.manifest["files"]["mesh.ply"] == (v.path / "mesh.ply").stat().st_size
        feats = np.load(v.path / "vertex_features.npy", mmap_mode="r")
        assert isinstance(feats, np.memmap) and feats.shape == (4, 3)
        assert v.n_objects == 3
        assert len(json.loads((v.path / "objects.json").read_text())) == 3

    def test_no_pickle_anywhere(self, kitchen, data_dir):
        write_version(kitchen, "kitchen")
        for path in data_dir.rglob("*"):
            assert path.suffix not in (".pkl", ".pickle")
            if path.is_file() and path.suffix in (".json", ".npy"):
                assert not path.read_bytes().startswith(b"\x80")

    def test_software_may_be_given(self, kitchen):
        with kitchen.new_version("kitchen") as draft:
            draft.manifest = {"software": "insitu 9.9 (custom)"}
        assert draft.version.manifest["software"] == "insitu 9.9 (custom)"

    def test_empty_version(self, kitchen):
        with kitchen.new_version("kitchen") as draft:
            pass
        assert draft.version.n_objects == 0
        assert kitchen.list_objects("kitchen", 0) == []


class TestAtomicity:
    def test_exception_leaves_nothing(self, kitchen, data_dir):
        write_version(kitchen, "kitchen")
        with pytest.raises(RuntimeError, match="boom"):
            with kitchen.new_version("kitchen") as draft:
                np.save(draft.path / "half.npy", np.zeros(10))
                raise RuntimeError("boom")
        assert not draft.path.exists()
        assert [v.name for v in kitchen.list_versions("kitchen")] == ["v000"]
        assert _visible(data_dir) == (["v000"], [])
        assert write_version(kitchen, "kitchen").name == "v001"

    @pytest.mark.parametrize(
        ("manifest", "objects", "match"),
        [
            ({"index": 3}, [], "reserved"),
            ({"x": float("nan")}, [], "not valid JSON"),
            ({"x": object()}, [], "not valid JSON"),
            ({}, [{"key": "a"}], "missing field"),
            ({}, make_objects(1) * 2, "more than once"),
            ({}, [{**make_objects(1)[0], "centroid": [0, 1]}], "centroid must be 3"),
            ({}, [{**make_objects(1)[0], "n_voxels": -1}], "n_voxels"),
            ({}, [{**make_objects(1)[0], "key": 5}], "key must be"),
        ],
    )
    def test_invalid_draft_leaves_nothing(self, kitchen, data_dir, manifest, objects, match):
        with pytest.raises(ConfigError, match=match):
            with kitchen.new_version("kitchen") as draft:
                draft.manifest = manifest
                draft.objects = objects
        assert kitchen.list_versions("kitchen") == []
        assert _visible(data_dir) == ([], [])

    def test_manifest_file_is_the_stores(self, kitchen):
        with pytest.raises(ConfigError, match=r"writes manifest\.json itself"):
            with kitchen.new_version("kitchen") as draft:
                (draft.path / "manifest.json").write_text("{}")
        assert kitchen.list_versions("kitchen") == []

    def test_objects_written_by_the_pipeline(self, kitchen):
        records = json.loads(json.dumps(make_objects(3), default=lambda a: a.tolist()))
        with kitchen.new_version("kitchen") as draft:
            text = json.dumps(records, indent=1)
            (draft.path / "objects.json").write_text(text)  # as save_scene does
        assert (draft.version.path / "objects.json").read_text() == text  # left as written
        assert [o["key"] for o in kitchen.list_objects("kitchen", 0)] == [
            "obj000",
            "obj001",
            "obj002",
        ]

    @pytest.mark.parametrize(
        ("content", "objects", "match"),
        [
            ("[]", make_objects(1), "one way only"),
            ("{not json", [], "not a JSON list"),
            ('[{"key": "a"}]', [], r"objects\.json: object #0: missing field"),
        ],
    )
    def test_bad_objects_file(self, kitchen, data_dir, content, objects, match):
        with pytest.raises(ConfigError, match=match):
            with kitchen.new_version("kitchen") as draft:
                (draft.path / "objects.json").write_text(content)
                draft.objects = objects
        assert kitchen.list_versions("kitchen") == []
        assert _visible(data_dir) == ([], [])

    def test_commit_failure_undoes_the_rename(self, kitchen, data_dir, monkeypatch):
        from insitu.store import _versions

        write_version(kitchen, "kitchen")

        def failing_insert(*args, **kwargs):
            raise OSError("disk full")

        monkeypatch.setattr(_versions, "insert_version", failing_insert)
        with pytest.raises(OSError, match="disk full"):
            write_version(kitchen, "kitchen")
        monkeypatch.undo()
        assert [v.name for v in kitchen.list_versions("kitchen")] == ["v000"]
        assert _visible(data_dir) == (["v000"], [])
        assert write_version(kitchen, "kitchen").name == "v001"

    def test_space_deleted_while_writing(self, kitchen):
        with pytest.raises(NotFound):
            with kitchen.new_version("kitchen") as draft:
                (draft.path / "a.bin").write_bytes(b"1")
                kitchen.delete_space("kitchen")
        assert kitchen.list_spaces() == []


class TestDeleteVersion:
    def test_delete(self, kitchen, data_dir):
        for _ in range(2):
            write_version(kitchen, "kitchen")
        label = kitchen.add_label("kitchen", "v000", "rename", {"key": "obj000"})
        kitchen.delete_version("kitchen", 0)
        assert [v.name for v in kitchen.list_versions("kitchen")] == ["v001"]
        assert not (data_dir / "kitchen" / "v000").exists()
        assert list((data_dir / ".insitu" / "trash").iterdir()) == []
        assert label.id not in [lab.id for lab in kitchen.list_labels("kitchen")]
        with pytest.raises(NotFound):
            kitchen.delete_version("kitchen", 0)

    def test_deleted_version_does_not_come_back(self, kitchen, data_dir):
        write_version(kitchen, "kitchen")
        kitchen.delete_version("kitchen", "v000")
        with Store(data_dir) as again:
            assert again.list_versions("kitchen") == []


class TestObjects:
    def test_records(self, kitchen):
        write_version(kitchen, "kitchen", n_objects=4)
        objs = kitchen.list_objects("kitchen", "v000")
        assert [o["key"] for o in objs] == ["obj000", "obj001", "obj002", "obj003"]
        first = objs[0]
        assert first["class_name"] == "chair"
        assert first["name"] is None
        assert first["n_voxels"] == 10
        assert first["centroid"] == [0.0, 0.5, 0.0]
        assert first["colour"] == [200, 100, 50]  # extra fields are kept

    def test_filters(self, kitchen):
        write_version(kitchen, "kitchen", n_objects=4)
        chairs = kitchen.list_objects("kitchen", 0, class_name="chair")
        assert [o["key"] for o in chairs] == ["obj000", "obj002"]
        kitchen.update_object("kitchen", 0, "obj002", name="grandpa's chair")
        named = kitchen.list_objects("kitchen", 0, name="grandpa's chair")
        assert [o["key"] for o in named] == ["obj002"]
        assert kitchen.list_objects("kitchen", 0, class_name="table", name="grandpa's chair") == []

    def test_update(self, kitchen):
        v = write_version(kitchen, "kitchen")
        rec = kitchen.update_object("kitchen", "v000", "obj001", name="desk", remembered=True)
        assert (rec["name"], rec["remembered"], rec["class_name"]) == ("desk", True, "table")
        again = kitchen.list_objects("kitchen", 0)[1]
        assert again == rec
        # the folder keeps the record as captured
        captured = json.loads((v.path / "objects.json").read_text())[1]
        assert captured["name"] is None and "remembered" not in captured

    def test_update_errors(self, kitchen):
        write_version(kitchen, "kitchen")
        with pytest.raises(NotFound, match="no object 'nope'"):
            kitchen.update_object("kitchen", 0, "nope", name="x")
        with pytest.raises(ConfigError, match="key cannot be changed"):
            kitchen.update_object("kitchen", 0, "obj000", key="other")
        with pytest.raises(ConfigError, match="name must be"):
            kitchen.update_object("kitchen", 0, "obj000", name=3)
        assert kitchen.list_objects("kitchen", 0)[0]["name"] is None
