"""The label log and background jobs."""

from __future__ import annotations

import pytest
from store_helpers import write_version

from insitu.errors import ConfigError, Conflict, NotFound
from insitu.store import Store


@pytest.fixture
def kitchen(store):
    store.create_space("kitchen")
    write_version(store, "kitchen")
    write_version(store, "kitchen")
    return store


class TestLabels:
    def test_round_trip(self, kitchen, data_dir):
        a = kitchen.add_label("kitchen", "v000", "rename", {"key": "obj000", "name": "my chair"})
        b = kitchen.add_label("kitchen", 1, "merge", {"keys": ["obj000", "obj001"]})
        c = kitchen.add_label("kitchen", None, "note", {"text": "moved the sofa"})
        assert (a.id, a.space, a.version, a.action, a.active) == (
            a.id,
            "kitchen",
            "v000",
            "rename",
            True,
        )
        assert a.payload == {"key": "obj000", "name": "my chair"}
        assert c.version is None
        assert [x.id for x in kitchen.list_labels("kitchen")] == [a.id, b.id, c.id]
        assert kitchen.list_labels("kitchen", "v001") == [b]

        undone = kitchen.undo_label("kitchen", a.id)
        assert not undone.active and undone.undone >= undone.created
        assert [x.id for x in kitchen.list_labels("kitchen")] == [b.id, c.id]
        assert [x.id for x in kitchen.list_labels("kitchen", include_undone=True)] == [
            a.id,
            b.id,
            c.id,
        ]
        with Store(data_dir) as again:  # survives a restart
            assert again.list_labels("kitchen", include_undone=True)[0] == undone

    def test_errors(self, kitchen):
        label = kitchen.add_label("kitchen", 0, "remember", {"key": "obj001"})
        kitchen.undo_label("kitchen", label.id)
        with pytest.raises(Conflict, match="already undone"):
            kitchen.undo_label("kitchen", label.id)
        with pytest.raises(NotFound, match="no label 999"):
            kitchen.undo_label("kitchen", 999)
        kitchen.create_space("office")
        with pytest.raises(NotFound):
            kitchen.undo_label("office", label.id)  # another space's label
        with pytest.raises(NotFound):
            kitchen.add_label("kitchen", "v009", "rename", {})
        with pytest.raises(ConfigError, match="action"):
            kitchen.add_label("kitchen", 0, "", {})
        with pytest.raises(ConfigError, match="payload must be a dict"):
            kitchen.add_label("kitchen", 0, "rename", ["x"])

    def test_ids_are_never_reused(self, kitchen):
        first = kitchen.add_label("kitchen", 1, "rename", {})
        kitchen.delete_version("kitchen", 1)
        assert kitchen.add_label("kitchen", 0, "rename", {}).id > first.id


class TestJobs:
    def test_lifecycle(self, kitchen):
        job = kitchen.create_job(
            "fuse", "kitchen", params={"capture": "/scans/3", "voxel_size_m": 0.04}
        )
        assert (job.kind, job.space, job.state, job.progress, job.stage) == (
            "fuse",
            "kitchen",
            "queued",
            0.0,
            "",
        )
        job = kitchen.update_job(job.id, state="running", stage="encoding", progress=0.25)
        assert (job.state, job.stage, job.progress) == ("running", "encoding", 0.25)
        assert job.updated >= job.created
        job = kitchen.update_job(job.id, state="done", result={"version": "v002"})
        assert (job.state, job.progress, job.result, job.finished) == (
            "done",
            1.0,
            {"version": "v002"},
            True,
        )
        assert kitchen.get_job(job.id) == job
        with pytest.raises(Conflict, match="already finished"):
            kitchen.update_job(job.id, progress=0.5)

    def test_cancel_stops_the_worker(self, kitchen):
        job = kitchen.create_job("train", "kitchen")
        kitchen.update_job(job.id, state="running")
        kitchen.update_job(job.id, state="cancelled")
        with pytest.raises(Conflict):
            kitchen.update_job(job.id, progress=0.9)

    def test_failure(self, kitchen):
        job = kitchen.create_job("fuse", "kitchen")
        job = kitchen.update_job(job.id, state="failed", error="CaptureError: no frames")
        assert (job.state, job.error) == ("failed", "CaptureError: no frames")

    def test_list(self, kitchen):
        kitchen.create_space("office")
        a = kitchen.create_job("fuse", "kitchen")
        b = kitchen.create_job("fuse", "office")
        c = kitchen.create_job("benchmark")
        assert [j.id for j in kitchen.list_jobs()] == [a.id, b.id, c.id]
        assert [j.id for j in kitchen.list_jobs("office")] == [b.id]
        assert c.space is None
        kitchen.delete_space("office")
        assert [j.id for j in kitchen.list_jobs()] == [a.id, c.id]

    def test_errors(self, kitchen):
        with pytest.raises(NotFound):
            kitchen.get_job("nope")
        with pytest.raises(NotFound):
            kitchen.update_job("nope", progress=0.1)
        with pytest.raises(NotFound):
            kitchen.create_job("fuse", "garage")
        job = kitchen.create_job("fuse", "kitchen")
        with pytest.raises(ConfigError, match="state must be one of"):
            kitchen.update_job(job.id, state="paused")
        for bad in (1.5, -0.1, float("nan")):
            with pytest.raises(ConfigError, match="between 0 and 1"):
                kitchen.update_job(job.id, progress=bad)
        with pytest.raises(ConfigError, match="not valid JSON"):
            kitchen.create_job("fuse", "kitchen", params={"x": float("inf")})
        assert kitchen.get_job(job.id).state == "queued"
