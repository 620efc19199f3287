"""Crash consistency: killed writers, cut-off commits, lost index rows, interrupted jobs."""

from __future__ import annotations

import json
import os
import shutil
import signal

import numpy as np
import pytest
from store_helpers import run_child, spawn_child, write_version

from insitu.store import INTERRUPTED, Store

needs_sigkill = pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")

# Child: start a version, write part of it, tell the parent where, then wait to be killed.
KILLED_MID_WRITE = """
import sys, time
from insitu.store import Store
store = Store(sys.argv[1])
with store.new_version("kitchen", capture_name="doomed") as draft:
    (draft.path / "volume.npz").write_bytes(bytes(1_000_000))
    print(draft.path, flush=True)
    time.sleep(60)
"""

# Child: crash (SIGKILL itself) after the folder is renamed into place, before the commit.
KILLED_BEFORE_COMMIT = """
import os, signal, sys
import numpy as np
from insitu.store import Store, _versions
_versions.insert_version = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)
store = Store(sys.argv[1])
with store.new_version("kitchen", capture_name="cut-off") as draft:
    np.save(draft.path / "vertex_features.npy", np.ones((5, 2), np.float16))
    draft.manifest = {"encoder": "fake"}
    draft.objects = [{"key": "k", "class_name": "mug", "n_voxels": 3,
                      "centroid": [0, 0, 0], "bbox_min": [0, 0, 0], "bbox_max": [1, 1, 1]}]
"""

# Child: a job writes its version and is killed after the rename, before the commit (the
# job's record still says running).
JOB_KILLED_BEFORE_COMMIT = """
import os, signal, sys
import numpy as np
from insitu.store import Store, _versions
_versions.insert_version = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)
store = Store(sys.argv[1])
job = store.create_job("process", "kitchen", params={"capture": "scan-3"})
store.update_job(job.id, state="running", progress=0.9, stage="save")
print(job.id, flush=True)
with store.new_version("kitchen", capture_name="scan-3") as draft:
    np.save(draft.path / "vertex_features.npy", np.ones((5, 2), np.float16))
    draft.manifest = {"encoder": "fake", "job": job.id}
    draft.objects = [{"key": "k", "class_name": "mug", "n_voxels": 3,
                      "centroid": [0, 0, 0], "bbox_min": [0, 0, 0], "bbox_max": [1, 1, 1]}]
"""

# Child: crash in delete_version after the folder went to the trash, before the commit.
KILLED_MID_DELETE = """
import os, signal, sys
from insitu.store import Store
real_rename = os.rename
def rename(src, dst):
    real_rename(src, dst)
    if "trash" in str(dst):
        os.kill(os.getpid(), signal.SIGKILL)
os.rename = rename
Store(sys.argv[1]).delete_version("kitchen", "v000")
"""

# Child: run a job, report, wait to be killed.
JOB_RUNNER = """
import sys, time
from insitu.store import Store
store = Store(sys.argv[1])
job = store.create_job("fuse", "kitchen", params={"capture": "scan-3"})
store.update_job(job.id, state="running", progress=0.3, stage="fusing")
print(job.id, flush=True)
time.sleep(60)
"""


@pytest.fixture
def kitchen(store):
    store.create_space("kitchen")
    for i in range(2):
        write_version(store, "kitchen", capture_name=f"scan{i}")
    return store


def _snapshot(store: Store) -> list:
    """Everything a reader sees of the kitchen's versions, files included."""
    out = []
    for v in store.list_versions("kitchen"):
        feats = np.load(v.path / "vertex_features.npy", mmap_mode="r")
        out.append((v.name, v.manifest, store.list_objects("kitchen", v.name), feats.tolist()))
    return out


def _reopen(data_dir):
    store = Store(data_dir, recover=False)
    return store, store.recover()


def _staged(data_dir):
    staging = data_dir / "kitchen" / ".staging"
    return sorted(p.name for p in staging.iterdir()) if staging.exists() else []


@needs_sigkill
def test_killed_mid_write(kitchen, data_dir):
    before = _snapshot(kitchen)
    child = spawn_child(KILLED_MID_WRITE, str(data_dir))
    try:
        staged = child.stdout.readline().strip()
        assert staged, child.stderr.read()
    finally:
        child.kill()
        child.wait(timeout=10)
        child.stdout.close()
        child.stderr.close()
    assert os.path.isdir(staged)
    assert _snapshot(kitchen) == before  # nothing half-written is visible meanwhile
    store, report = _reopen(data_dir)
    with store:
        assert report.removed == [staged]
        assert not os.path.exists(staged) and _staged(data_dir) == []
        assert _snapshot(store) == before
        assert write_version(store, "kitchen").name == "v002"


@needs_sigkill
def test_killed_after_rename_before_commit(kitchen, data_dir):
    proc = run_child(KILLED_BEFORE_COMMIT, str(data_dir), ok=False)
    assert proc.returncode == -signal.SIGKILL
    assert (data_dir / "kitchen" / "v002" / "manifest.json").is_file()
    assert len(kitchen.list_versions("kitchen")) == 2  # not indexed until recovery
    store, report = _reopen(data_dir)
    with store:
        assert report.registered_versions == ["kitchen/v002"]
        v = store.get_version("kitchen", "v002")
        assert v.capture_name == "cut-off"
        assert v.manifest["encoder"] == "fake"
        assert [o["key"] for o in store.list_objects("kitchen", 2)] == ["k"]
        assert np.load(v.path / "vertex_features.npy").shape == (5, 2)
        assert [x.name for x in store.list_versions("kitchen")] == ["v000", "v001", "v002"]
        assert write_version(store, "kitchen").name == "v003"
        assert not store.recover().changed


@needs_sigkill
def test_killed_mid_delete_stays_deleted(kitchen, data_dir):
    proc = run_child(KILLED_MID_DELETE, str(data_dir), ok=False)
    assert proc.returncode == -signal.SIGKILL
    store, report = _reopen(data_dir)
    with store:
        assert report.dropped_versions == ["kitchen/v000"]
        assert [v.name for v in store.list_versions("kitchen")] == ["v001"]
        assert list((data_dir / ".insitu" / "trash").iterdir()) == []


@needs_sigkill
@needs_sigkill
def test_job_killed_after_its_version_was_written_is_done(kitchen, data_dir):
    """The job's record tells the truth after the crash: its version exists, so it is done
    and names it (a client trusting "failed" would upload again: a duplicate)."""
    proc = run_child(JOB_KILLED_BEFORE_COMMIT, str(data_dir), ok=False)
    assert proc.returncode == -signal.SIGKILL
    job_id = proc.stdout.strip()
    store, report = _reopen(data_dir)
    with store:
        assert report.registered_versions == ["kitchen/v002"]
        assert report.failed_jobs == [job_id] and report.finished_jobs == [job_id]
        job = store.get_job(job_id)
        assert (job.state, job.error, job.progress) == ("done", None, 1.0)
        assert job.result == {"version": "v002", "n_objects": 1, "recovered": True}
        assert [v.name for v in store.list_versions("kitchen")] == ["v000", "v001", "v002"]
        assert not store.recover().changed
    # A job interrupted before its version was written stays failed.
    other = kitchen.create_job("process", "kitchen")
    kitchen.update_job(other.id, state="failed", error=INTERRUPTED)
    assert kitchen.recover().finished_jobs == []
    assert kitchen.get_job(other.id).state == "failed"


def test_running_job_of_killed_process_fails(kitchen, data_dir):
    child = spawn_child(JOB_RUNNER, str(data_dir))
    try:
        job_id = child.stdout.readline().strip()
        assert job_id, child.stderr.read()
        # the child is alive: opening another store must not touch its job
        with Store(data_dir) as other:
            assert other.get_job(job_id).state == "running"
    finally:
        child.kill()
        child.wait(timeout=10)
        child.stdout.close()
        child.stderr.close()
    report = kitchen.recover()
    assert report.failed_jobs == [job_id]
    job = kitchen.get_job(job_id)
    assert (job.state, job.error, job.stage, job.progress) == ("failed", INTERRUPTED, "fusing", 0.3)
    assert job.params == {"capture": "scan-3"}


def test_jobs_of_a_closed_store_fail_on_reopen(data_dir):
    with Store(data_dir) as first:
        first.create_space("kitchen")
        queued = first.create_job("train", "kitchen").id
        running = first.create_job("fuse", "kitchen").id
        first.update_job(running, state="running")
        done = first.create_job("fuse", None).id
        first.update_job(done, state="done", result={"version": "v000"})
    with Store(data_dir) as again:
        states = {j.id: (j.state, j.error) for j in again.list_jobs()}
    assert states == {
        queued: ("failed", INTERRUPTED),
        running: ("failed", INTERRUPTED),
        done: ("done", None),
    }


def test_live_store_keeps_its_staging(kitchen, data_dir):
    with kitchen.new_version("kitchen") as draft:
        (draft.path / "a.bin").write_bytes(b"1")
        with Store(data_dir) as other:  # another opener runs recovery meanwhile
            assert draft.path.is_dir()
            job = kitchen.create_job("fuse", "kitchen")
            assert not other.recover().changed
    assert draft.version.name == "v002"
    assert kitchen.get_job(job.id).state == "queued"


def test_row_without_folder_is_dropped(kitchen, data_dir):
    kitchen.add_label("kitchen", "v000", "remember", {"key": "obj000"})
    shutil.rmtree(data_dir / "kitchen" / "v000")
    report = kitchen.recover()
    assert report.dropped_versions == ["kitchen/v000"]
    assert [v.name for v in kitchen.list_versions("kitchen")] == ["v001"]
    assert kitchen.list_labels("kitchen") == []
    assert write_version(kitchen, "kitchen").name == "v002"


def test_space_row_without_folder_is_dropped(kitchen, data_dir):
    shutil.rmtree(data_dir / "kitchen")
    assert kitchen.recover().dropped_spaces == ["kitchen"]
    assert kitchen.list_spaces() == []


def test_index_is_rebuilt_from_folders(kitchen, data_dir):
    before = _snapshot(kitchen)
    kitchen.close()
    for path in data_dir.glob("insitu.sqlite*"):
        path.unlink()
    store, report = _reopen(data_dir)
    with store:
        assert report.registered_spaces == ["kitchen"]
        assert report.registered_versions == ["kitchen/v000", "kitchen/v001"]
        assert _snapshot(store) == before


def test_foreign_folders_are_left_alone(kitchen, data_dir):
    junk = data_dir / "kitchen" / "v007"
    junk.mkdir()
    (junk / "manifest.json").write_text(json.dumps({"format": "other"}))
    (data_dir / "photos").mkdir()
    (data_dir / "photos" / "a.jpg").write_bytes(b"x")
    (data_dir / "empty").mkdir()  # what a create_space killed right after mkdir leaves
    report = kitchen.recover()
    assert sorted(p.split(":")[0] for p in report.ignored) == [
        str(data_dir / "kitchen" / "v007"),
        str(data_dir / "photos"),
    ]
    assert junk.is_dir() and (data_dir / "photos" / "a.jpg").exists()
    assert not (data_dir / "empty").exists()
    assert [v.name for v in kitchen.list_versions("kitchen")] == ["v000", "v001"]
    assert write_version(kitchen, "kitchen").name == "v008"  # never onto a folder in use
