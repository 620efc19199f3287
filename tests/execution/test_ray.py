"""The Ray backend on a small local cluster (2 workers): exact reduction, failures, batches."""

from __future__ import annotations

import io
import os
import signal
import threading
import time
import zipfile
from dataclasses import replace

import pytest
import ray
from execution_helpers import N_FRAMES, assert_same_volume, broken_copy

from insitu.batch import BatchJob, run_batch, summary_table
from insitu.cli import main
from insitu.errors import ConfigError, InsituError
from insitu.execution import LocalBackend, ShardError
from insitu.execution.ray_backend import RayBackend, check_reachable
from insitu.spaces import load_vocabulary, process_capture
from insitu.store import Store

# One xdist worker owns the cluster; 2 CPUs, a small object store.
pytestmark = pytest.mark.xdist_group("ray")


@pytest.fixture(scope="module")
def backend():
    b = RayBackend(
        workers=2,
        shard_frames=6,
        init_options={"num_cpus": 2, "object_store_memory": 300 * 2**20},
    )
    yield b
    b.close()
    assert not ray.is_initialized()  # the backend stops the local cluster it started


@pytest.fixture(scope="module")
def fused_locally(capture, options):
    return LocalBackend().fuse(
        capture, options, load_vocabulary(options.vocabulary_file), progress=False
    )


def test_reduced_volume_equals_the_local_backend(backend, capture, options, fused_locally):
    vocab = load_vocabulary(options.vocabulary_file)
    fused = backend.fuse(capture, options, vocab, progress=False)
    assert_same_volume(fused.volume, fused_locally.volume)
    t = fused.timings.to_dict()
    assert t["frames"] == N_FRAMES
    assert (t["backend"], t["workers"], t["shards"]) == ("ray", 2, 4)
    assert t["bytes_per_frame"] > 0
    assert (fused.encoder_name, fused.feature_dim) == (
        fused_locally.encoder_name,
        fused_locally.feature_dim,
    )


def test_a_killed_worker_is_restarted_and_the_volume_is_still_exact(
    backend, capture, options, fused_locally
):
    vocab = load_vocabulary(options.vocabulary_file)
    backend.fuse(capture, options, vocab, progress=False)  # workers up and warm
    victim = backend._pool.actors[0]
    pid = ray.get(victim.describe.remote())["pid"]
    finished = threading.Event()
    killed_mid_run = []

    def kill_soon():
        time.sleep(1.0)
        killed_mid_run.append(not finished.is_set())
        os.kill(pid, signal.SIGKILL)

    killer = threading.Thread(target=kill_soon)
    killer.start()
    fused = backend.fuse(capture, options, vocab, progress=False)
    finished.set()
    killer.join()
    assert killed_mid_run == [True]
    assert ray.get(victim.describe.remote())["pid"] != pid  # restarted
    # Retried shards are counted once: the same volume as without the failure.
    assert_same_volume(fused.volume, fused_locally.volume)


def test_failing_shard_names_the_frame_and_the_cause(backend, capture, options, tmp_path):
    broken = broken_copy(capture, tmp_path / "broken", frame=13)
    store = Store(tmp_path / "data")
    with pytest.raises(ShardError, match=r"shard 2, frame 13 .*frame-000013\.depth\.png"):
        process_capture(store, "home", broken, options, backend=backend, progress=False)
    assert store.list_spaces() == []  # nothing stored


def test_batch_reports_the_failure_and_goes_on(backend, capture, options, tmp_path):
    broken = broken_copy(capture, tmp_path / "broken", frame=2)
    store = Store(tmp_path / "data")
    jobs = [
        BatchJob("hall", broken, options),
        BatchJob("kitchen", capture, replace(options, capture=replace(options.capture, stride=2))),
    ]
    failed, ok = run_batch(store, jobs, backend, progress=False)
    assert not failed.ok and "frame 2" in failed.error and failed.version is None
    assert ok.ok and ok.version == "v000" and ok.frames == N_FRAMES // 2
    assert [s.name for s in store.list_spaces()] == ["kitchen"]
    table = summary_table([failed, ok])
    assert "FAILED" in table and "1 of 2 captures processed, 1 failed" in table


def test_a_built_encoder_is_refused(backend, capture, options):
    with pytest.raises(ConfigError, match="loads the encoder in each worker"):
        backend.fuse(capture, options, load_vocabulary(options.vocabulary_file), encoder=object())


def test_workers_that_cannot_start_fail_with_the_reason(backend, capture, options):
    # The fixture's 2 workers hold both CPUs: 2 more cannot be placed.
    crowded = RayBackend(workers=2, start_timeout_s=3)
    with pytest.raises(InsituError, match=r"did not start within 3 s.*CPUs .*free"):
        crowded.fuse(capture, options, load_vocabulary(options.vocabulary_file), progress=False)
    crowded.close()
    assert ray.is_initialized()  # it did not start the cluster, so it does not stop it


def test_cli_process_on_ray(backend, capture, vocabulary_file, tmp_path, capsys):
    # The cluster the fixture started is reused (not shut down) by the command; its workers
    # make room for the command's.
    backend.release_workers()
    rc = main(
        [
            "process",
            str(capture),
            "--space",
            "room",
            "--create",
            "--data",
            str(tmp_path / "data"),
            "--encoder",
            "bridge:lite0",
            "--vocabulary",
            str(vocabulary_file),
            "--voxel",
            "0.05",
            "--device",
            "cpu",
            "--max-frames",
            "8",
            "--backend",
            "ray",
            "--workers",
            "2",
            "--shard-frames",
            "4",
            "--no-progress",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "room/v000: 8 frames" in out and "on 2 Ray workers (2 shards" in out
    assert ray.is_initialized()
    timings = Store(tmp_path / "data").get_version("room", "latest").manifest["timings"]
    assert (timings["backend"], timings["workers"], timings["shards"]) == ("ray", 2, 2)


@pytest.mark.parametrize(
    ("resources", "device", "expected"),
    [
        ({"CPU": 16.0, "GPU": 4.0}, None, (4, 1.0)),  # one worker per GPU
        ({"CPU": 16.0, "GPU": 4.0}, "cpu", (16, 0.0)),  # GPUs left alone when asked for cpu
        ({"CPU": 16.0}, None, (16, 0.0)),  # one worker per CPU
    ],
)
def test_workers_follow_the_cluster_resources(backend, monkeypatch, resources, device, expected):
    monkeypatch.setattr(backend, "workers", None)
    monkeypatch.setattr(backend, "cluster", lambda: resources)
    assert backend._plan_workers(device) == expected


def test_cuda_on_a_cluster_without_gpus_is_refused(backend, monkeypatch):
    monkeypatch.setattr(backend, "cluster", lambda: {"CPU": 8.0})
    with pytest.raises(ConfigError, match="has no GPUs"):
        backend._plan_workers("cuda")


def test_an_encoder_that_does_not_load_in_the_workers_is_reported_whole(backend, capture, options):
    missing = replace(options, encoder="openclip:ViT-B-16/laion2b_s34b_b88k")
    with pytest.raises(InsituError, match=r"could not load encoder .*insitu never downloads"):
        backend.fuse(capture, missing, load_vocabulary(options.vocabulary_file), progress=False)


def test_an_unreachable_cluster_fails_fast():
    # Nothing listens on port 9 of this machine; the check does not wait for Ray's retries.
    with pytest.raises(ConnectionError, match=r"nothing answers at 127\.0\.0\.1:9"):
        check_reachable("ray://127.0.0.1:9", timeout_s=2)


def test_server_processes_uploads_on_ray(backend, capture, vocabulary_file, tmp_path):
    from fastapi.testclient import TestClient

    from insitu.server import create_app
    from insitu.server.settings import ServerSettings

    backend.release_workers()  # the cluster's 2 CPUs go to the server's workers
    token = "ray-test-token-0123456789"
    settings = ServerSettings(
        data=tmp_path / "data",
        token=token,
        encoder="bridge:lite0",
        device="cpu",
        voxel_size_m=0.05,
        vocabulary_file=str(vocabulary_file),
        backend="ray",
        ray_workers=2,
    )
    archive = io.BytesIO()
    with zipfile.ZipFile(archive, "w") as zf:
        for f in sorted(capture.iterdir()):
            zf.write(f, f"scan/{f.name}")
    with TestClient(create_app(settings)) as client:
        client.headers["Authorization"] = f"Bearer {token}"
        assert client.post("/api/v1/spaces", json={"name": "home"}).status_code == 201
        r = client.post(
            "/api/v1/spaces/home/versions?max_frames=8",
            content=archive.getvalue(),
            headers={"Content-Type": "application/zip"},
        )
        assert r.status_code == 202, r.text
        deadline = time.monotonic() + 240
        while not (job := client.get(f"/api/v1/jobs/{r.json()['id']}").json())["finished"]:
            assert time.monotonic() < deadline, job
            time.sleep(0.2)
        assert job["state"] == "done", job
        v = client.get(f"/api/v1/spaces/home/versions/{job['result']['version']}").json()
    timings = v["manifest"]["timings"]
    assert (timings["backend"], timings["workers"], v["manifest"]["capture"]["frames_used"]) == (
        "ray",
        2,
        8,
    )
    assert ray.is_initialized()  # the server used the running cluster and left it running


def test_cli_batch_on_ray(backend, capture, vocabulary_file, tmp_path, capsys):
    backend.release_workers()
    broken_copy(capture, tmp_path / "broken", frame=5)
    batch = tmp_path / "batch.yaml"
    batch.write_text(
        f"""
backend: ray
workers: 2
shard_frames: 4
defaults: {{encoder: "bridge:lite0", voxel: 0.05, device: cpu, max_frames: 8,
           vocabulary: "{vocabulary_file}"}}
captures:
  - {{capture: "{capture}", space: kitchen}}
  - {{capture: broken, space: hall}}
  - {{capture: "{capture}", space: office, stride: 2}}
"""
    )
    rc = main(["batch", str(batch), "--data", str(tmp_path / "data"), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 1, out
    assert "3 captures on the ray backend" in out
    assert "2 of 3 captures processed, 1 failed" in out
    assert "FAILED: " in out and "shard 1, frame 5" in out
    store = Store(tmp_path / "data")
    assert sorted(s.name for s in store.list_spaces()) == ["kitchen", "office"]
    office = store.get_version("office", "latest").manifest
    assert office["timings"]["backend"] == "ray" and office["capture"]["frames_used"] == 8
