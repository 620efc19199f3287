"""Live capture over the WebSocket: the protocol round trip, a live session's final version
against the upload of the same frames, back-pressure, reconnects, bad frames, auth, and the
viewer routes (mesh deltas, objects, search) while the session runs."""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from server_helpers import (
    API,
    AUTH,
    TOKEN,
    SlowEncoder,
    client_for,
    copy_data,
    wait_job,
    zip_folder,
)
from starlette.websockets import WebSocketDisconnect

from insitu.capture import open_capture
from insitu.fusion import FusionConfig, load_volume
from insitu.live.client import encode_frame, setup_for
from insitu.live.protocol import pack_frame
from insitu.scene.io import load_scene
from insitu.spaces import VOLUME_DIR, ProcessOptions, process_capture
from insitu.store import Store

pytestmark = pytest.mark.xdist_group("live")


@pytest.fixture(scope="module")
def frames(synth):
    return list(open_capture(synth.day1))


def stream_url(space: str) -> str:
    return f"{API}/spaces/{space}/live/stream"


def open_session(ws, frame, **setup) -> dict:
    ws.send_text(json.dumps(setup_for(frame, **setup).to_message()))
    return ws.receive_json()


def until(ws, kinds: set[str], *, index: int | None = None) -> dict:
    """The next message of one of ``kinds`` (for ``index``, if given); others are skipped."""
    for _ in range(1000):
        msg = ws.receive_json()
        if msg["type"] in kinds and (index is None or msg.get("index") == index):
            return msg
    raise AssertionError(f"no {kinds} message")


def send_lockstep(ws, frames, color_format: str = "png") -> list[dict]:
    """Send each frame and wait for its answer (fused or error): no frame is dropped."""
    out = []
    for f in frames:
        ws.send_bytes(encode_frame(f, color_format=color_format))
        out.append(until(ws, {"fused", "error", "dropped", "duplicate"}, index=f.index))
    return out


def close_session(ws) -> dict:
    ws.send_text(json.dumps({"type": "close"}))
    return until(ws, {"closed", "error"})


def test_live_session_equals_the_upload_of_the_same_frames(synth, frames, tmp_path):
    """Round trip: open, frames, close; the version equals the uploaded capture's (same
    objects and mesh) and its kept volume the library's (TSDF within 1e-5)."""
    with client_for(synth, tmp_path / "data") as c:
        with c.websocket_connect(stream_url("room"), headers=AUTH) as ws:
            hello = open_session(ws, frames[0], feature_stride=1, keep_volume=True)
            assert hello["type"] == "session" and not hello["resumed"] and hello["fused"] == 0
            answers = send_lockstep(ws, frames)
            assert [a["type"] for a in answers] == ["fused"] * len(frames)
            assert all(a["features"] for a in answers)
            closed = close_session(ws)
        assert closed["type"] == "closed" and closed["version"] == "v000"
        r = c.post(
            f"{API}/spaces/room/versions",
            content=zip_folder(synth.day1),
            headers={"Content-Type": "application/zip"},
        )
        assert r.status_code == 202, r.text
        assert wait_job(c, r.json()["id"])["state"] == "done"
        live_objects = c.get(f"{API}/spaces/room/versions/v000/objects").json()["data"]
        upload_objects = c.get(f"{API}/spaces/room/versions/v001/objects").json()["data"]
        assert live_objects, "the live version has objects"
        assert live_objects == upload_objects
        manifest = c.get(f"{API}/spaces/room/versions/v000").json()
        assert manifest["capture_name"].startswith("live-")
    with Store(tmp_path / "data") as store:
        live_v, upload_v = store.get_version("room", "v000"), store.get_version("room", "v001")
        a, b = load_scene(live_v.path), load_scene(upload_v.path)
        assert np.array_equal(a.voxel_coords, b.voxel_coords)
        np.testing.assert_allclose(a.mesh.vertices, b.mesh.vertices, atol=1e-5)
        assert live_v.manifest["capture"]["frames_used"] == len(frames)
        live_vol = load_volume(live_v.path / VOLUME_DIR)
    opts = ProcessOptions(
        fusion=FusionConfig(voxel_size_m=0.08), vocabulary_file=str(synth.vocab), keep_volume=True
    )
    with Store(tmp_path / "ref") as store:
        v = process_capture(store, "room", synth.day1, opts, encoder=synth.encoder, progress=False)
        ref = load_volume(v.path / VOLUME_DIR)
    assert live_vol.n_blocks == ref.n_blocks and live_vol.frames_integrated == len(frames)
    rows = ref.rows_of(live_vol.block_coords)
    assert bool((rows >= 0).all())
    np.testing.assert_allclose(live_vol.tsdf().numpy(), ref.tsdf()[rows].numpy(), atol=1e-5)
    np.testing.assert_allclose(live_vol.weight.numpy(), ref.weight[rows].numpy(), atol=1e-5)


def test_backpressure_drops_and_strides_and_says_so(synth, frames, tmp_path):
    """An encoder far slower than the frame rate: frames beyond the queue are dropped with a
    message each, the automatic stride computes features on every k-th frame only, and
    every frame sent gets exactly one answer."""
    slow = SlowEncoder(synth.encoder, 0.15)
    with client_for(synth, tmp_path / "data", with_encoder=slow, live_queue_frames=2) as c:
        with c.websocket_connect(stream_url("room"), headers=AUTH) as ws:
            assert open_session(ws, frames[0])["queue_frames"] == 2
            for f in frames:
                ws.send_bytes(encode_frame(f, color_format="png"))
            answers: dict[int, str] = {}
            features = 0
            while len(answers) < len(frames):
                msg = until(ws, {"fused", "dropped", "error"})
                assert msg["index"] not in answers, "one answer per frame"
                answers[msg["index"]] = msg["type"]
                features += msg.get("features", False)
            ws.send_text(json.dumps({"type": "stats"}))
            stats = until(ws, {"stats"})
            closed = close_session(ws)
    kinds = list(answers.values())
    assert "dropped" in kinds and "error" not in kinds
    assert stats["dropped"] == kinds.count("dropped") and stats["fused"] == kinds.count("fused")
    assert stats["feature_stride"] > 1 and features < kinds.count("fused")
    assert closed["type"] == "closed"


def test_reconnect_resumes_the_session_and_refuses_duplicates(synth, frames, tmp_path):
    with client_for(synth, tmp_path / "data") as c:
        with c.websocket_connect(stream_url("room"), headers=AUTH) as ws:
            session = open_session(ws, frames[0], feature_stride=1)["session"]
            send_lockstep(ws, frames[:4])
        # The client dropped without closing: the session and its volume wait for it.
        status = c.get(f"{API}/spaces/room/live").json()
        assert status["fused"] == 4 and status["session"] == session
        with c.websocket_connect(stream_url("room"), headers=AUTH) as ws:
            ws.send_text(json.dumps({"type": "open", "session": session}))
            hello = ws.receive_json()
            assert (
                hello["resumed"] and hello["fused"] == 4 and hello["last_index"] == frames[3].index
            )
            answers = send_lockstep(ws, frames[2:])  # re-sends two it already has
            assert [a["type"] for a in answers[:2]] == ["duplicate", "duplicate"]
            assert all(a["type"] == "fused" for a in answers[2:])
            closed = close_session(ws)
        v = c.get(f"{API}/spaces/room/versions/{closed['version']}?manifest=true").json()
        assert v["manifest"]["capture"]["frames_used"] == len(frames)
        assert c.get(f"{API}/spaces/room/live").status_code == 404


def test_out_of_order_frames_are_fused_and_the_newest_pose_is_kept(synth, frames, tmp_path):
    order = [frames[i] for i in (3, 0, 2, 1)]
    with client_for(synth, tmp_path / "data") as c:
        with c.websocket_connect(stream_url("room"), headers=AUTH) as ws:
            open_session(ws, frames[0])
            assert [a["type"] for a in send_lockstep(ws, order)] == ["fused"] * 4
            status = c.get(f"{API}/spaces/room/live").json()
            assert status["last_index"] == frames[3].index
            np.testing.assert_allclose(status["pose"], frames[3].T_world_cam, atol=1e-6)
            assert c.delete(f"{API}/spaces/room/live").status_code == 204


def _frame_with(frame, **changes) -> bytes:
    """A frame message with header fields changed (``color`` / ``depth`` bytes replaced)."""
    good = encode_frame(frame, color_format="png")
    n = int.from_bytes(good[:4], "little")
    header = json.loads(good[4 : 4 + n])
    color = good[4 + n : 4 + n + header["color"]["size"]]
    depth = good[4 + n + header["color"]["size"] :]
    color, depth = changes.pop("color_bytes", color), changes.pop("depth_bytes", depth)
    header.update(changes)
    return pack_frame(header, color, depth)


def test_bad_frames_get_an_error_and_nothing_is_fused(synth, frames, tmp_path):
    f = frames[0]
    rot = np.eye(4)
    rot[0, 0] = 2.0  # not a rotation
    bad = {
        "not a frame": b"\x05\x00",
        "corrupt colour": _frame_with(f, color_bytes=b"\xff\xd8garbage"),
        "pose": _frame_with(f, pose=rot.ravel().tolist()),
        "raw depth size": _frame_with(
            f, depth={"format": "u16", "width": 10, "height": 10}, depth_bytes=b"\x00" * 7
        ),
        "principal point": _frame_with(f, K_depth=[100.0, 100.0, 5.0, 5.0]),
    }
    with client_for(synth, tmp_path / "data") as c:
        with c.websocket_connect(stream_url("room"), headers=AUTH) as ws:
            open_session(ws, f)
            details = {}
            for what, data in bad.items():
                ws.send_bytes(data)
                msg = until(ws, {"error", "fused"})
                assert msg["type"] == "error", what
                details[what] = msg["detail"]
            ws.send_text("hello")
            assert "binary" in until(ws, {"error"})["detail"]
            assert c.get(f"{API}/spaces/room/live").json()["fused"] == 0
            # The frame whose colour was corrupt may be sent again, corrected.
            assert send_lockstep(ws, [f])[0]["type"] == "fused"
            status = c.get(f"{API}/spaces/room/live").json()
            assert status["fused"] == 1 and status["errors"] == len(bad)
            c.delete(f"{API}/spaces/room/live")
    assert "4-byte header" in details["not a frame"]
    assert "frame 0: color" in details["corrupt colour"]
    assert "pose" in details["pose"] and "rotation" in details["pose"]
    assert "7 bytes" in details["raw depth size"]
    assert "principal point" in details["principal point"]


def test_the_socket_and_the_live_routes_need_the_token(synth, frames, tmp_path):
    with client_for(synth, tmp_path / "data") as c:
        c.headers.pop("Authorization")
        for headers in ({}, {"Authorization": "Bearer wrong-token-0123456789"}):
            with pytest.raises(WebSocketDisconnect) as err:
                with c.websocket_connect(stream_url("room"), headers=headers) as ws:
                    ws.receive_json()
            assert err.value.code == 1008
        for path in ("", "/mesh", "/objects", "/search?text=chair", "/search/heat?text=chair"):
            assert c.get(f"{API}/spaces/room/live{path}").status_code == 401
        assert c.post(f"{API}/spaces/room/live/close").status_code == 401


def test_refused_opens_close_with_a_reason(synth, frames, tmp_path):
    with client_for(synth, tmp_path / "data") as c:
        cases = [
            ({"type": "open", "pose_convention": "left-handed"}, 4422, "pose_convention"),
            ({"type": "open", "session": "nope"}, 4404, "no live session"),
            ({"type": "frames"}, 4422, "first message"),
        ]
        for msg, code, words in cases:
            with c.websocket_connect(stream_url("room"), headers=AUTH) as ws:
                ws.send_text(json.dumps(msg))
                err = ws.receive_json()
                assert err["type"] == "error" and words in err["detail"]
                with pytest.raises(WebSocketDisconnect) as closed:
                    ws.receive_json()
                assert closed.value.code == code
        with c.websocket_connect(stream_url("room"), headers=AUTH) as first:
            open_session(first, frames[0])
            with c.websocket_connect(stream_url("room"), headers=AUTH) as second:
                err = open_session(second, frames[0])
                assert err["type"] == "error" and "already has a live session" in err["detail"]
            c.delete(f"{API}/spaces/room/live")


def _decode(chunk: dict) -> tuple[np.ndarray, np.ndarray]:
    v = np.frombuffer(base64.b64decode(chunk["vertices"]), "<f4").reshape(-1, 3)
    f = np.frombuffer(base64.b64decode(chunk["faces"]), "<u4").reshape(-1, 3)
    return v, f


def test_viewers_get_mesh_deltas_objects_and_search_while_scanning(synth, frames, tmp_path):
    with client_for(synth, tmp_path / "data") as c:
        with c.websocket_connect(stream_url("room"), headers=AUTH) as ws:
            open_session(ws, frames[0], feature_stride=1)
            send_lockstep(ws, frames[:3])
            first = _wait_mesh(c, since=0)
            assert first["chunks"] and first["pose"] is not None
            faces = 0
            for chunk in first["chunks"]:
                v, f = _decode(chunk)
                assert len(v) == chunk["n_vertices"] and (f < len(v)).all()
                faces += len(f)
            assert faces > 100
            assert c.get(f"{API}/spaces/room/live/mesh?since={first['seq']}").json()["chunks"] == []
            send_lockstep(ws, frames[3:6])
            later = _wait_mesh(c, since=first["seq"])
            assert later["chunks"] and {len(later["chunks"])} <= set(range(1, 10**6))
            assert all(ch["revision"] > first["seq"] for ch in later["chunks"])
            objects = c.get(f"{API}/spaces/room/live/objects").json()
            assert objects["count"] > 0
            names = {o["class_name"] for o in objects["data"] if not o["stuff"]}
            target = sorted(names)[0]
            hits = c.get(f"{API}/spaces/room/live/search", params={"text": target}).json()
            assert hits["objects"][0]["class_name"] == target
            c.delete(f"{API}/spaces/room/live")


def _heat(c, text: str) -> tuple[dict, dict[tuple, tuple[np.ndarray, np.ndarray]]]:
    """The live heat search and, per chunk key, (vertices, relevance) with the chunk's
    vertices as `/live/mesh` has them at the same revision."""
    heat = c.get(f"{API}/spaces/room/live/search/heat", params={"text": text}).json()
    mesh = {tuple(ch["key"]): ch for ch in c.get(f"{API}/spaces/room/live/mesh").json()["chunks"]}
    out = {}
    for ch in heat["chunks"]:
        rel = np.frombuffer(base64.b64decode(ch["relevance"]), "<f2").astype(np.float32)
        colors = np.frombuffer(base64.b64decode(ch["colors"]), "u1")
        assert len(rel) == ch["n_vertices"] and len(colors) == 3 * len(rel)
        assert ((rel >= 0) & (rel <= 1)).all()
        drawn = mesh[tuple(ch["key"])]
        assert drawn["revision"] == ch["revision"], "the heat is for the chunk as meshed"
        out[tuple(ch["key"])] = (_decode(drawn)[0], rel)
    return heat, out


def test_live_search_paints_the_growing_mesh(synth, frames, tmp_path):
    """While scanning, a search ranks the live objects and gives the relevance of every
    vertex of every mesh chunk: hot on the object the text names, and covering the chunks
    that later frames add."""
    with client_for(synth, tmp_path / "data") as c:
        with c.websocket_connect(stream_url("room"), headers=AUTH) as ws:
            open_session(ws, frames[0], feature_stride=1)
            send_lockstep(ws, frames[:4])
            _settled_mesh(c)
            objects = c.get(f"{API}/spaces/room/live/objects").json()["data"]
            target = sorted(o["class_name"] for o in objects if not o["stuff"])[0]
            heat, chunks = _heat(c, target)
            assert heat["fused"] == 4 and heat["session"] and heat["heat_low"] < heat["heat_high"]
            top = heat["objects"][0]
            assert top["class_name"] == target and top["score"] > 0
            assert set(heat) > set(c.get(f"{API}/spaces/room/live/search?text={target}").json())
            v = np.concatenate([v for v, _ in chunks.values()])
            rel = np.concatenate([r for _, r in chunks.values()])
            inside = np.all(
                (v >= np.subtract(top["bbox_min"], 0.04)) & (v <= np.add(top["bbox_max"], 0.04)),
                axis=1,
            )
            assert inside.any() and not inside.all()
            assert rel[inside].mean() > heat["heat_low"] > rel[~inside].mean()
            send_lockstep(ws, frames[4:])
            later = _settled_mesh(c)
            heat2, chunks2 = _heat(c, target)
            assert heat2["fused"] == len(frames) and heat2["seq"] == later > heat["seq"]
            new = [k for k in chunks2 if k not in chunks]
            assert new, "the later frames added chunks, and the heat map covers them"
            assert heat2["objects"][0]["class_name"] == target
            c.delete(f"{API}/spaces/room/live")


def _settled_mesh(c, timeout_s: float = 20.0) -> int:
    """Wait until the ticker has meshed every fused frame (no new frames arrive); returns
    the mesh sequence number."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        seq = c.get(f"{API}/spaces/room/live").json()["mesh_seq"]
        if seq == last and seq > 0:
            return seq
        last = seq
        time.sleep(0.8)  # longer than the ticker's 0.5 s
    raise AssertionError("the live mesh did not settle")


def _wait_mesh(c, since: int, timeout_s: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        out = c.get(f"{API}/spaces/room/live/mesh?since={since}").json()
        if out["seq"] > since:
            return out
        time.sleep(0.05)
    raise AssertionError("no mesh delta")


def test_insitu_stream_replays_a_capture_to_a_real_server(synth, seeded, tmp_path):
    """`insitu stream` against uvicorn on 127.0.0.1 (real sockets, the websockets client)."""
    from test_live import REPO, launch

    server = launch(synth, copy_data(seeded, tmp_path / "data"), tmp_path / "server.log")
    try:
        env = os.environ | {"PYTHONPATH": str(REPO / "src")}
        to = f"{server.url}/spaces/walk"
        cli = "import sys; from insitu.cli import main; sys.exit(main(sys.argv[1:]))"
        cmd = [sys.executable, "-c", cli, "stream", str(synth.day1), "--to", to]
        refused = subprocess.run(
            [*cmd, "--token", "wrong-token-0123456789"], capture_output=True, text=True, env=env
        )
        assert refused.returncode == 1 and "403" in refused.stderr
        out = subprocess.run(
            [*cmd, "--token", TOKEN, "--fps", "30", "--color", "png"],
            capture_output=True,
            text=True,
            env=env,
            timeout=120,
        )
        assert out.returncode == 0, out.stdout + out.stderr
        assert f"sent {len(open_capture(synth.day1))} frames" in out.stdout
        assert "closed into version v000" in out.stdout and "latency" in out.stdout
        with server.client() as c:
            assert c.get("/spaces/walk/versions/v000").json()["n_objects"] > 0
    finally:
        server.stop()


def _crash(client) -> None:
    """What a crash leaves of a server: its memory is gone (the sessions' threads end, no
    version is made at shutdown), the data directory stays as it was."""
    ctx = client.app.state.ctx
    for session in ctx.live.close_all():
        session.stop()
    ctx.live = None


def _assert_equals_processed(store: Store, version: str, synth, tmp_path) -> None:
    """``version`` of ``room`` equals the library's processing of all of day 1 (what an
    upload of the same frames stores; the round-trip test checks the two): same objects,
    surface voxels and mesh, TSDF and weights within 1e-5."""
    live_v = store.get_version("room", version)
    opts = ProcessOptions(
        fusion=FusionConfig(voxel_size_m=0.08), vocabulary_file=str(synth.vocab), keep_volume=True
    )
    with Store(tmp_path / "ref") as ref_store:
        ref_v = process_capture(
            ref_store, "room", synth.day1, opts, encoder=synth.encoder, progress=False
        )
        a, b = load_scene(live_v.path), load_scene(ref_v.path)
        ref = load_volume(ref_v.path / VOLUME_DIR)
    assert [(o.key, o.n_voxels) for o in a.objects] == [(o.key, o.n_voxels) for o in b.objects]
    assert a.objects, "the version has objects"
    assert np.array_equal(a.voxel_coords, b.voxel_coords)
    np.testing.assert_allclose(a.mesh.vertices, b.mesh.vertices, atol=1e-5)
    vol = load_volume(live_v.path / VOLUME_DIR)
    rows = ref.rows_of(vol.block_coords)
    assert vol.n_blocks == ref.n_blocks and bool((rows >= 0).all())
    np.testing.assert_allclose(vol.tsdf().numpy(), ref.tsdf()[rows].numpy(), atol=1e-5)
    np.testing.assert_allclose(vol.weight.numpy(), ref.weight[rows].numpy(), atol=1e-5)


def test_a_session_survives_a_server_crash(synth, frames, tmp_path):
    """Frames are recorded as they are fused: after a crash the next server rebuilds the
    session from them, the device resumes it by id and sends the rest, and the version it
    closes into equals the processing of all the frames."""
    data = tmp_path / "data"
    with client_for(synth, data) as c:
        with c.websocket_connect(stream_url("room"), headers=AUTH) as ws:
            session = open_session(ws, frames[0], feature_stride=1, keep_volume=True)["session"]
            send_lockstep(ws, frames[:7])
        _crash(c)
    with client_for(synth, data) as c:  # a new server on the same data directory
        status = c.get(f"{API}/spaces/room/live").json()
        assert status["session"] == session and not status["connected"]
        with c.websocket_connect(stream_url("room"), headers=AUTH) as ws:
            ws.send_text(json.dumps({"type": "open", "session": session}))
            hello = ws.receive_json()
            assert hello["resumed"] and hello["fused"] == 7
            assert hello["last_index"] == frames[6].index
            answers = send_lockstep(ws, frames[5:])
            assert [a["type"] for a in answers] == ["duplicate"] * 2 + ["fused"] * 5
            closed = close_session(ws)
        assert closed["type"] == "closed", closed
        assert not (data / ".server" / "live" / session).exists(), "its frames are removed"
    with Store(data) as store:
        _assert_equals_processed(store, closed["version"], synth, tmp_path)


def test_a_crashed_session_can_be_closed_without_its_device(synth, frames, tmp_path):
    """A journal line torn by the crash is not fused (the device was never told it was);
    the rebuilt session closes into a version of the frames before it."""
    data = tmp_path / "data"
    with client_for(synth, data) as c:
        with c.websocket_connect(stream_url("room"), headers=AUTH) as ws:
            session = open_session(ws, frames[0])["session"]
            send_lockstep(ws, frames[:3])
        _crash(c)
    folder = data / ".server" / "live" / session
    with open(folder / "fused.jsonl", "a") as journal:
        journal.write('{"index": 3, "feat')
    with client_for(synth, data) as c:
        r = c.post(f"{API}/spaces/room/live/close")
        assert r.status_code == 200, r.text
        v = c.get(f"{API}/spaces/room/versions/{r.json()['version']}?manifest=true").json()
        assert v["manifest"]["capture"]["frames_used"] == 3
        assert c.get(f"{API}/spaces/room/live").status_code == 404
    assert not folder.exists()
