"""Against live uvicorn servers on 127.0.0.1 (subprocesses): a client session, a burst of
concurrent queries while a job runs, `insitu serve` itself, and crash consistency (SIGKILL in
the middle of processing and of user actions, then a restart)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from server_helpers import API, AUTH, copy_data, zip_folder

from insitu.store import INTERRUPTED, Store

HERE = Path(__file__).parent
LAUNCHER = HERE / "live_server.py"
REPO = HERE.parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """A server subprocess; ``url`` is its API root."""

    def __init__(self, cmd: list[str], log: Path, port: int, env: dict | None = None) -> None:
        self.port, self.log = port, log
        self.url = f"http://127.0.0.1:{port}{API}"
        self._out = open(log, "ab")
        self.proc = subprocess.Popen(
            cmd, stdout=self._out, stderr=subprocess.STDOUT, cwd=REPO, env=env
        )

    def wait_ready(self, timeout_s: float = 90.0) -> LiveServer:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"server exited: {self.log.read_text()[-3000:]}")
            try:
                if httpx.get(f"{self.url}/health", timeout=1).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise AssertionError(f"server not ready in {timeout_s} s: {self.log.read_text()[-3000:]}")

    def client(self, timeout: float = 30) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers=AUTH, timeout=timeout)

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)
        self._out.close()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._out.close()
        return self.proc.returncode


def launch(synth, data: Path, log: Path, *extra: str) -> LiveServer:
    port = free_port()
    cmd = [
        sys.executable,
        str(LAUNCHER),
        "--data",
        str(data),
        "--port",
        str(port),
        "--captures",
        f"{synth.day1},{synth.day2}",
        "--vocabulary",
        str(synth.vocab),
        *extra,
    ]
    return LiveServer(cmd, log, port).wait_ready()


@pytest.fixture(scope="module")
def live(synth, seeded, tmp_path_factory):
    root = tmp_path_factory.mktemp("live")
    data = copy_data(seeded, root / "data")
    slow = ("--encode-delay", "0.3", "--slow-actions", "5")
    server = launch(synth, data, root / "server-a.log", *slow)
    yield server, data, root
    server.stop()


def _upload(c: httpx.Client, synth) -> dict:
    r = c.post(
        "/spaces/home/versions",
        content=zip_folder(synth.day1),
        headers={"Content-Type": "application/zip"},
    )
    assert r.status_code == 202, r.text
    return r.json()


def _wait(c: httpx.Client, job_id: str, cond, timeout_s: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = c.get(f"/jobs/{job_id}").json()
        if cond(job):
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id}: condition not met in {timeout_s} s: {job}")


def test_a_session_against_a_live_server(synth, live):
    server, _, _ = live
    assert httpx.get(f"{server.url}/spaces").status_code == 401
    with server.client() as c:
        assert c.get("/version").json()["api"] == "1"
        assert [s["name"] for s in c.get("/spaces").json()["data"]] == ["home"]
        job = _upload(c, synth)
        events = []
        with c.stream("GET", f"/jobs/{job['id']}/events") as r:
            for line in r.iter_lines():
                if line.startswith("data: "):
                    events.append(json.loads(line[6:]))
                    if events[-1]["progress"] > 0.2:
                        break
        assert events[-1]["state"] == "running" and events[-1]["stage"] == "fuse"
        assert c.post(f"/jobs/{job['id']}/cancel").json()["state"] == "cancelled"
        search = c.get("/spaces/home/versions/v000/search", params={"text": "tv"}).json()
        assert search["objects"][0]["key"] == "tv:0"
        mesh = c.get("/spaces/home/versions/v000/mesh")
        assert mesh.headers["content-type"] == "model/gltf-binary" and mesh.content[:4] == b"glTF"
        _wait(c, job["id"], lambda j: j["finished"])


def test_a_burst_of_queries_while_a_job_runs(synth, live):
    """20 concurrent clients x 10 queries during processing: no errors (latency is measured
    by benchmarks/server_load.py, not asserted here)."""
    server, _, _ = live
    errors: list[str] = []
    with server.client() as c:
        job = _upload(c, synth)
        _wait(c, job["id"], lambda j: j["state"] == "running")
        texts = ["tv", "a chair", "teddy bear", "something to sit on", "vase"]

        def client_run(i: int) -> int:
            done = 0
            with server.client() as own:
                for k in range(10):
                    text = texts[(i + k) % len(texts)]
                    kind = k % 3
                    if kind == 0:
                        r = own.get("/spaces/home/versions/v000/search", params={"text": text})
                    elif kind == 1:
                        r = own.get(
                            "/spaces/home/versions/v001/search/relevance", params={"text": text}
                        )
                    else:
                        r = own.get("/spaces/home/versions/v000/objects")
                    if r.status_code != 200:
                        errors.append(f"{r.status_code} {r.text[:200]}")
                    done += 1
            return done

        with ThreadPoolExecutor(20) as pool:
            assert sum(pool.map(client_run, range(20))) == 200
        still = c.get(f"/jobs/{job['id']}").json()
        assert still["state"] in ("running", "done"), still
        c.post(f"/jobs/{job['id']}/cancel")
        _wait(c, job["id"], lambda j: j["finished"])
    assert not errors, errors[:5]


def test_insitu_serve_command(tmp_path):
    """`insitu serve` on a fresh data directory: token generated (0600) and printed once,
    bound to loopback, auth enforced, a clean stop on SIGTERM."""
    port = free_port()
    data = tmp_path / "data"
    env = {k: v for k, v in os.environ.items() if not k.startswith("INSITU_")}
    main = "import sys; from insitu.cli import main; sys.exit(main(sys.argv[1:]))"
    cmd = [sys.executable, "-c", main, "serve", "--data", str(data), "--port", str(port)]
    server = LiveServer(cmd, tmp_path / "serve.log", port, env=env).wait_ready()
    try:
        token_file = data / ".server" / "token"
        assert token_file.stat().st_mode & 0o777 == 0o600
        token = token_file.read_text().strip()
        assert httpx.get(f"{server.url}/spaces").status_code == 401
        r = httpx.get(f"{server.url}/spaces", headers={"Authorization": f"Bearer {token}"})
        assert r.status_code == 200 and r.json() == {"data": [], "count": 0}
        assert httpx.get(f"{server.url}/docs").status_code == 200
    finally:
        code = server.stop()
    log = server.log.read_text()
    assert code in (0, -signal.SIGTERM)  # uvicorn re-raises the signal after a clean stop
    assert "Application shutdown complete" in log
    assert log.count(token) == 1


def test_sigkill_in_the_middle_of_processing_and_actions(synth, live):
    """SIGKILL while a processing job fuses and while user actions are in flight; after a
    restart every earlier version and label is intact, the job is failed, and nothing
    half-written is visible (no version, no staging or upload leftovers)."""
    server, data, root = live
    with server.client() as c:
        done = c.post("/spaces/home/versions/v000/objects/tv:0/rename", json={"name": "telly"})
        assert done.status_code == 200
        before = {v["name"]: v for v in c.get("/spaces/home/versions").json()["data"]}
        manifests = {n: c.get(f"/spaces/home/versions/{n}").json()["manifest"] for n in before}
        job = _upload(c, synth)
        _wait(c, job["id"], lambda j: j["state"] == "running" and j["progress"] > 0.1)

        def slow_action() -> None:
            with server.client(timeout=10) as own:
                try:
                    own.post(
                        "/spaces/home/versions/v000/objects/vase:0/rename",
                        json={"name": "slow-vase"},
                    )
                except httpx.TransportError:
                    pass  # the server was killed under it

        thread = threading.Thread(target=slow_action)
        thread.start()
        time.sleep(1.0)  # the action is in the server now, its label not yet written
        assert c.get(f"/jobs/{job['id']}").json()["state"] == "running"
    server.kill()
    thread.join(15)
    assert list((data / ".server" / "uploads").glob("*"))  # the kill left the upload behind

    server = launch(synth, data, root / "server-b.log")
    try:
        with server.client() as c:
            after = {v["name"]: v for v in c.get("/spaces/home/versions").json()["data"]}
            assert after == before
            for name, manifest in manifests.items():
                assert c.get(f"/spaces/home/versions/{name}").json()["manifest"] == manifest
                assert c.get(f"/spaces/home/versions/{name}/mesh").status_code == 200
            labels = c.get("/spaces/home/versions/v000/labels").json()["data"]
            assert [(lab["action"], lab["payload"]) for lab in labels] == [
                ("rename", {"key": "tv:0", "name": "telly"})
            ]
            assert c.get("/spaces/home/versions/v000/objects/tv:0").json()["name"] == "telly"
            assert c.get("/spaces/home/versions/v000/objects/vase:0").json()["name"] is None
            failed = c.get(f"/jobs/{job['id']}").json()
            assert failed["state"] == "failed" and failed["error"] == INTERRUPTED
        assert not list((data / "home" / ".staging").glob("*"))
        assert not list((data / ".server" / "uploads").glob("*"))
        with Store(data) as store:  # the index agrees with the folders
            assert [v.name for v in store.list_versions("home")] == list(before)
    finally:
        server.stop()


# Where the server kills itself (tests/server/live_server.py --kill-at), and whether the
# upload's version exists afterwards (the crash came after its index commit or rename).
KILL_POINTS = {
    "extract": False,
    "check": False,
    "queued": False,
    "fuse": False,
    "views": False,
    "save": False,
    "manifest": False,
    "commit": True,  # the folder was in place: recovery registers it
    "done": True,
    "cleanup": True,
    "label": False,
}


def _truth(c: httpx.Client, data: Path) -> dict:
    """Versions (by name: manifest) and process jobs as a restarted server reports them,
    after checking that the jobs tell the truth about the versions."""
    versions = {
        v["name"]: c.get(f"/spaces/home/versions/{v['name']}").json()["manifest"]
        for v in c.get("/spaces/home/versions").json()["data"]
    }
    made_by = [m["job"] for m in versions.values() if "job" in m]
    assert len(made_by) == len(set(made_by)), f"a job made two versions: {made_by}"
    jobs = [j for j in c.get("/jobs").json()["data"] if j["kind"] == "process"]
    for job in jobs:
        assert job["state"] in ("done", "failed"), job  # nothing runs after a restart
        mine = [name for name, m in versions.items() if m.get("job") == job["id"]]
        if job["state"] == "done":
            assert mine == [job["result"]["version"]], (job, mine)
        else:
            assert mine == [] and job["error"] == INTERRUPTED, (job, mine)
    assert not list((data / "home" / ".staging").glob("*"))
    assert not list((data / ".server" / "uploads").glob("*"))
    return {"versions": versions, "jobs": {j["id"]: j["state"] for j in jobs}}


def test_sigkill_at_every_step_loses_and_duplicates_nothing(synth, seeded, tmp_path):
    """The server is killed at each of 11 points of an upload's way to a version and of a
    user action; after every restart no version is lost or doubled, every job's state is
    true (done and naming its version exactly when the version exists), and nothing
    half-made is visible. Each restarted server checks the last kill, then dies at the next
    point."""
    data = copy_data(seeded, tmp_path / "data")
    archive = zip_folder(synth.day1)
    seen, last = None, None
    for point in [*KILL_POINTS, None]:
        extra = ("--kill-at", point) if point else ()
        server = launch(synth, data, tmp_path / "server.log", *extra)
        with server.client(timeout=60) as c:
            now = _truth(c, data)
            labels = c.get("/spaces/home/versions/v000/labels").json()["count"]
            if seen is not None:
                _check_after_kill(last, seen, now, labels)
            if point is None:
                break
            try:
                if point == "label":
                    c.post("/spaces/home/versions/v000/objects/tv:0/rename", json={"name": "x"})
                else:
                    up = c.post(
                        "/spaces/home/versions?max_frames=4",
                        content=archive,
                        headers={"Content-Type": "application/zip"},
                    )
                    assert up.status_code == 202, (point, up.text)
                    _wait(c, up.json()["id"], lambda j: False, timeout_s=60)
            except httpx.TransportError:
                pass  # killed under the request, or while we polled
        assert server.proc.wait(60) == -signal.SIGKILL, point
        server._out.close()
        seen, last = now, point
    server.stop()


def _check_after_kill(point: str, seen: dict, now: dict, labels: int) -> None:
    for name, manifest in seen["versions"].items():  # nothing lost
        assert now["versions"].get(name) == manifest, (point, name)
    new = sorted(set(now["versions"]) - set(seen["versions"]))
    version_made = KILL_POINTS[point]
    assert len(new) == (1 if version_made else 0), (point, new)
    jobs = set(now["jobs"]) - set(seen["jobs"])
    if point in ("extract", "check", "label"):
        assert not jobs, point  # killed before any job existed
    else:
        (job,) = jobs
        assert now["jobs"][job] == ("done" if version_made else "failed"), (point, now["jobs"])
    assert labels == 0  # the action killed before its label was stored is not there
