"""Every route through TestClient: a tour of the whole API (which also checks that it touched
every route of the OpenAPI schema), then each resource in more detail."""

from __future__ import annotations

import io
import json
import re
import time

import numpy as np
import pytest
import trimesh
from server_helpers import (
    API,
    SlowEncoder,
    TinyEncoder,
    client_for,
    tar_folder,
    wait_job,
    zip_folder,
)

from insitu.capture import open_capture
from insitu.live.client import encode_frame, setup_for
from insitu.spaces import search as library_search
from insitu.store import Store


def _events(client, job_id: str) -> list[dict]:
    out = []
    with client.stream("GET", f"{API}/jobs/{job_id}/events") as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("data: "):
                out.append(json.loads(line[6:]))
    return out


def test_tour_of_every_route(synth, client):
    seen: list[tuple[str, str]] = []
    client.event_hooks["response"] = [lambda r: seen.append((r.request.method, r.request.url.path))]

    def call(method: str, path: str, expect: int, **kw):
        r = client.request(method, API + path, **kw)
        assert r.status_code == expect, (method, path, r.status_code, r.text[:300])
        return r

    assert call("GET", "/health", 200, headers={"Authorization": ""}).json() == {"status": "ok"}
    assert call("GET", "/version", 200).json()["api"] == "1"
    schema = call("GET", "/openapi.json", 200).json()
    assert "text/html" in call("GET", "/docs", 200).headers["content-type"]
    call("POST", "/spaces", 201, json={"name": "office", "description": "tour"})
    assert "office" in [s["name"] for s in call("GET", "/spaces", 200).json()["data"]]
    assert call("GET", "/spaces/office", 200).json()["n_versions"] == 0
    up = call(
        "POST",
        "/spaces/office/versions",
        202,
        content=zip_folder(synth.day1),
        headers={"Content-Type": "application/zip"},
    )
    job = up.json()
    assert up.headers["Location"] == f"{API}/jobs/{job['id']}"
    events = _events(client, job["id"])
    assert events[-1]["state"] == "done" and events[-1]["result"]["version"] == "v000"
    assert job["id"] in [j["id"] for j in call("GET", "/jobs", 200).json()["data"]]
    assert call("GET", f"/jobs/{job['id']}", 200).json()["progress"] == 1.0
    call("POST", f"/jobs/{job['id']}/cancel", 409)  # already done
    assert call("GET", "/spaces/office/versions", 200).json()["count"] == 1
    manifest = call("GET", "/spaces/office/versions/v000", 200).json()["manifest"]
    assert manifest["capture"]["frames_used"] == 12 and "path" not in manifest["capture"]
    objects = call("GET", "/spaces/office/versions/v000/objects?stuff=false", 200).json()["data"]
    a, b = objects[0]["key"], objects[1]["key"]
    call("GET", f"/spaces/office/versions/v000/objects/{a}", 200)
    call("POST", f"/spaces/office/versions/v000/objects/{a}/rename", 200, json={"name": "mine"})
    call("POST", f"/spaces/office/versions/v000/objects/{b}/remember", 200)
    call("POST", f"/spaces/office/versions/v000/objects/{b}/forget", 200)
    merged = call("POST", "/spaces/office/versions/v000/objects/merge", 200, json={"keys": [a, b]})
    undo = {"label_id": merged.json()["label"]["id"]}
    call("POST", "/spaces/office/versions/v000/objects/undo", 200, json=undo)
    assert call("GET", "/spaces/office/versions/v000/labels", 200).json()["count"] == 3
    call("GET", "/spaces/office/versions/v000/mesh", 200)
    call("GET", "/spaces/office/versions/v000/mesh?format=ply&color=class", 200)
    call("GET", f"/spaces/office/versions/v000/objects/{a}/mesh", 200)
    call("GET", "/spaces/office/versions/v000/search?text=tv", 200)
    call("GET", "/spaces/office/versions/v000/search/relevance?text=tv", 200)
    call("GET", "/spaces/office/versions/v000/search/mesh?text=tv", 200)
    for path, code in (
        ("/spaces/home/learn", 409),  # nothing remembered on home
        ("/spaces/home/model", 200),  # trained: false
        ("/spaces/home/diff?base=v000", 409),  # no model yet
        ("/spaces/home/diff/carry-over?base=v000", 409),  # no model yet
        ("/spaces/home/versions/v001/missing/mesh", 409),  # no model yet
    ):
        post = path.endswith("learn") or "carry-over" in path
        call("POST" if post else "GET", path, code)
    # Live capture: a device's session (the WebSocket), what viewers see, close and discard.
    frames = list(open_capture(synth.day1))[:3]
    with client.websocket_connect(f"{API}/spaces/office/live/stream") as ws:
        ws.send_text(json.dumps(setup_for(frames[0], feature_stride=1).to_message()))
        assert ws.receive_json()["type"] == "session"
        for f in frames:
            ws.send_bytes(encode_frame(f, color_format="png"))
            answer = ws.receive_json()
            while answer["type"] == "stats":
                answer = ws.receive_json()
            assert answer["type"] == "fused", answer
        assert call("GET", "/live", 200).json()["count"] == 1
        assert call("GET", "/spaces/office/live", 200).json()["fused"] == 3
        call("GET", "/spaces/office/live/mesh?since=0", 200)
        call("GET", "/spaces/office/live/objects", 200)
        call("GET", "/spaces/office/live/search?text=tv", 200)
        assert call("GET", "/spaces/office/live/search/heat?text=tv", 200).json()["fused"] == 3
        assert call("POST", "/spaces/office/live/close", 200).json()["version"] == "v001"
    with client.websocket_connect(f"{API}/spaces/office/live/stream") as ws:
        ws.send_text(json.dumps(setup_for(frames[0]).to_message()))
        assert ws.receive_json()["type"] == "session"
        call("DELETE", "/spaces/office/live", 204)
    call("GET", "/spaces/office/live", 404)
    call("DELETE", "/spaces/office/versions/v000", 204)
    call("DELETE", "/spaces/office", 204)
    call("GET", "/spaces/office", 404)

    routes = {(m.upper(), p) for p, item in schema["paths"].items() for m in item}
    missed = sorted(
        (m, p)
        for m, p in routes
        if not any(
            sm == m and re.fullmatch(re.sub(r"\{[^/]+\}", "[^/]+", p), sp) for sm, sp in seen
        )
    )
    assert not missed, f"routes the tour did not call: {missed}"


def test_upload_tar_gz_as_multipart(synth, client):
    files = {"file": ("day2.tar.gz", tar_folder(synth.day2), "application/gzip")}
    r = client.post(f"{API}/spaces/home/versions?voxel_size_m=0.1", files=files)
    assert r.status_code == 202, r.text
    job = wait_job(client, r.json()["id"])
    assert job["state"] == "done", job
    v = client.get(f"{API}/spaces/home/versions/{job['result']['version']}").json()
    assert v["name"] == "v002" and v["capture_name"] == "day2"
    assert v["manifest"]["voxel_size_m"] == 0.1
    assert not any((client.app.state.ctx.uploads).iterdir())  # the upload is gone


def test_job_progress_is_pushed_in_order(synth, client):
    r = client.post(
        f"{API}/spaces/home/versions",
        content=zip_folder(synth.day1),
        headers={"Content-Type": "application/zip"},
    )
    events = _events(client, r.json()["id"])
    progress = [e["progress"] for e in events]
    assert progress == sorted(progress) and progress[-1] == 1.0
    stages = [e["stage"] for e in events]
    assert "fuse" in stages and "scene" in stages and events[-1]["finished"]
    assert client.get(f"{API}/jobs?space=home&state=done").json()["count"] == 1


@pytest.fixture
def slow_client(synth, data_dir):
    """A client whose processing takes 0.25 s per frame (to cancel it in the middle)."""
    with client_for(synth, data_dir, with_encoder=SlowEncoder(synth.encoder, 0.25)) as c:
        yield c


def _upload(client, synth) -> dict:
    r = client.post(
        f"{API}/spaces/home/versions",
        content=zip_folder(synth.day1),
        headers={"Content-Type": "application/zip"},
    )
    assert r.status_code == 202, r.text
    return r.json()


def test_cancel_running_and_queued_jobs(synth, slow_client, data_dir):
    c = slow_client
    running, queued = _upload(c, synth), _upload(c, synth)
    for _ in range(400):
        job = c.get(f"{API}/jobs/{running['id']}").json()
        if job["state"] == "running" and job["progress"] > 0:
            break
        time.sleep(0.02)
    assert c.get(f"{API}/jobs/{queued['id']}").json()["state"] == "queued"
    assert c.post(f"{API}/jobs/{queued['id']}/cancel").json()["state"] == "cancelled"
    assert c.post(f"{API}/jobs/{running['id']}/cancel").json()["state"] == "cancelled"
    # delete is refused while a job of the space is unfinished; cancelled ones do not count
    for _ in range(400):
        if c.get(f"{API}/version").json()["jobs_running"] == 0:
            break
        time.sleep(0.02)
    for j in (running, queued):
        final = c.get(f"{API}/jobs/{j['id']}").json()
        assert final["state"] == "cancelled" and final["error"] == "cancelled by the user"
    assert [v["name"] for v in c.get(f"{API}/spaces/home/versions").json()["data"]] == [
        "v000",
        "v001",
    ]
    assert not any(c.app.state.ctx.uploads.iterdir())
    assert not any((data_dir / "home" / ".staging").glob("*"))


def test_delete_space_refused_while_a_job_runs(synth, slow_client):
    job = _upload(slow_client, synth)
    r = slow_client.delete(f"{API}/spaces/home")
    assert r.status_code == 409 and "cancel" in r.json()["detail"]
    slow_client.post(f"{API}/jobs/{job['id']}/cancel")


def test_object_filters(shared_client):
    c = shared_client
    everything = c.get(f"{API}/spaces/home/versions/v000/objects").json()
    things = c.get(f"{API}/spaces/home/versions/v000/objects?stuff=false").json()
    assert things["count"] < everything["count"] and not any(o["stuff"] for o in things["data"])
    big = c.get(f"{API}/spaces/home/versions/v000/objects?min_voxels=50").json()["data"]
    assert big and all(o["n_voxels"] >= 50 for o in big)
    walls = c.get(f"{API}/spaces/home/versions/v000/objects?class_name=wall").json()["data"]
    assert [o["class_name"] for o in walls] == ["wall"]
    assert c.get(f"{API}/spaces/home/versions/latest/objects?remembered=true").json()["count"] == 0


def test_actions_merge_rename_remember_undo(client):
    base = f"{API}/spaces/home/versions/v000/objects"
    # Two things, largest first (any classes: a user merges what belongs together).
    things = [o for o in client.get(base).json()["data"] if not o["stuff"]]
    tables = [o["key"] for o in sorted(things, key=lambda o: -o["n_voxels"])]
    assert len(tables) >= 2
    single = client.get(f"{base}/{tables[0]}").json()
    merged = client.post(f"{base}/merge", json={"keys": tables[:2], "name": "big table"}).json()
    obj = merged["object"]
    assert obj["members"] == tables[:2] and obj["name"] == "big table" and obj["remembered"]
    assert obj["n_voxels"] > single["n_voxels"]
    part = client.get(f"{base}/{tables[1]}").json()
    assert part["merged_into"] == tables[0]
    listed = [o["key"] for o in client.get(base).json()["data"]]
    assert tables[1] not in listed
    assert tables[1] in [o["key"] for o in client.get(f"{base}?include_merged=true").json()["data"]]
    # the merged object's mesh holds both parts
    one = client.get(f"{API}/spaces/home/versions/v000/objects/{tables[0]}/mesh")
    glb = trimesh.load(io.BytesIO(one.content), file_type="glb", force="mesh")
    assert int(one.headers["X-Vertex-Count"]) == len(glb.vertices)
    # acting on a part is refused; undo brings it back
    r = client.post(f"{base}/{tables[1]}/rename", json={"name": "x"})
    assert r.status_code == 409 and tables[0] in r.json()["detail"]
    undone = client.post(f"{base}/undo", json={"label_id": merged["label"]["id"]}).json()
    assert undone["label"]["undone"] is not None
    assert client.get(f"{base}/{tables[1]}").json()["merged_into"] is None
    renamed = client.post(f"{base}/{tables[1]}/rename", json={"name": "  side table "}).json()
    assert renamed["object"]["name"] == "side table"
    assert client.get(f"{base}?name=side table").json()["count"] == 1
    labels = client.get(f"{API}/spaces/home/versions/v000/labels?include_undone=true").json()
    assert [lab["action"] for lab in labels["data"]] == ["merge", "rename"]
    # the labels are in the store, in the format insitu.learn replays
    with Store(client.app.state.ctx.settings.data_dir) as store:
        assert [lab.payload for lab in store.list_labels("home", "v000")] == [
            {"key": tables[1], "name": "side table"}
        ]


def test_meshes_by_coloring(shared_client):
    c = shared_client
    base = f"{API}/spaces/home/versions/v000/mesh"
    meshes = {}
    for color in ("rgb", "class", "object"):
        r = c.get(f"{base}?color={color}")
        assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
        meshes[color] = trimesh.load(io.BytesIO(r.content), file_type="glb", force="mesh")
    n = int(c.get(base).headers["X-Vertex-Count"])
    assert all(len(m.vertices) == n for m in meshes.values())
    rgb, cls = (meshes[k].visual.vertex_colors[:, :3] for k in ("rgb", "class"))
    assert not np.array_equal(rgb, cls)
    ply = c.get(f"{base}?format=ply&color=object")
    assert ply.content.startswith(b"ply") and ply.headers["content-type"] == "application/x-ply"
    heat = c.get(f"{base}?color=heat&text=tv")
    assert heat.content == c.get(f"{API}/spaces/home/versions/v000/search/mesh?text=tv").content


def test_search_matches_the_library(synth, shared_client):
    c = shared_client
    r = c.get(f"{API}/spaces/home/versions/v000/search/relevance?text=tv")
    assert r.headers["content-type"] == "application/octet-stream"
    rel = np.frombuffer(r.content, dtype="<f2")
    assert len(rel) == int(r.headers["X-Vertex-Count"])
    data_dir = c.app.state.ctx.settings.data_dir
    with Store(data_dir) as store:
        _, _, expected = library_search(store, "home", "tv", version="v000", encoder=synth.encoder)
    np.testing.assert_allclose(rel, expected.relevance, atol=1e-3)
    body = c.get(f"{API}/spaces/home/versions/v000/search?text=tv&top_k=3").json()
    assert body["vertex_count"] == len(rel) and len(body["objects"]) <= 3
    assert body["objects"][0]["key"] == expected.objects[0].key == "tv:0"


def test_demo_space_on_first_start(synth, tmp_path):
    enc = TinyEncoder()
    options = {"demo": True, "demo_frames": 2, "encoder": enc.name}
    with client_for(synth, tmp_path / "data", with_encoder=enc, **options) as c:
        job = c.get(f"{API}/jobs?space=demo").json()["data"][0]
        job = wait_job(c, job["id"], timeout_s=120)
        assert job["state"] == "done", job
        versions = c.get(f"{API}/spaces/demo/versions").json()["data"]
        assert [v["name"] for v in versions] == job["result"]["versions"]
        assert c.get(f"{API}/spaces/demo/versions/v000/mesh").status_code == 200
    with client_for(synth, tmp_path / "data", with_encoder=enc, **options) as c:  # no second job
        assert c.get(f"{API}/jobs?space=demo").json()["count"] == 1


def test_versions_and_meshes_say_where_up_is(shared_client):
    """The synthetic room stands on z = 0: its up is +z, the version says so, and the meshes
    are gravity-aligned (GLB +Y up by its node's rotation, PLY +Z up), with per-vertex class
    and object ids; objects carry boxes upright on it."""
    c = shared_client
    base = f"{API}/spaces/home/versions/v000"
    up = np.asarray(c.get(base).json()["up"])
    listed = c.get(f"{API}/spaces/home/versions").json()["data"]
    assert listed[0]["up"] == list(up)
    assert np.degrees(np.arccos(up @ [0, 0, 1.0])) < 2.0
    glb = trimesh.load(io.BytesIO(c.get(f"{base}/mesh?color=class").content), file_type="glb")
    transform, _ = glb.graph[glb.graph.nodes_geometry[0]]
    np.testing.assert_allclose(transform[:3, :3] @ up, [0, 1, 0], atol=1e-6)
    (geometry,) = glb.geometry.values()
    assert {"_class_id", "_object_id"} <= set(geometry.vertex_attributes)
    heat = trimesh.load(io.BytesIO(c.get(f"{base}/search/mesh?text=tv").content), file_type="glb")
    (geometry,) = heat.geometry.values()
    assert geometry.vertex_attributes["_relevance"].max() <= 1.0
    ply = c.get(f"{base}/mesh?format=ply").content
    assert b"comment insitu: +z is up" in ply[:500] and b"property int object_id" in ply[:1000]
    objects = c.get(f"{base}/objects").json()["data"]
    assert all(np.asarray(o["box"]["axes"][2]) @ up > 0.9999 for o in objects)
