"""The viewer on a space being scanned: a device streams into it over the WebSocket (the
reference client against the real server) and the page's mesh grows chunk by chunk, the
device's frustum moves, and the closed session's version appears."""

from __future__ import annotations

import base64
import json
import threading
import time

import httpx
import numpy as np
import pytest
from server_helpers import AUTH, TOKEN
from viewer_helpers import ARTIFACTS, login, wait_mesh
from websockets.sync.client import connect

from insitu.capture import open_capture
from insitu.live.client import encode_frame, stream_frames

pytestmark = pytest.mark.xdist_group("viewer")


def _live_state(page) -> tuple[int, int, list[float] | None]:
    """(mesh seq, chunks drawn, the frustum's apex) as the page has them."""
    return page.evaluate(
        """() => {
          const l = window.insitu.live, p = l.frustum.geometry.attributes.position;
          return [l.seq, l.chunks.size, l.frustum.visible && p ? Array.from(p.array.slice(0, 3)) : null];
        }"""
    )


def test_live_space_grows_and_its_frustum_moves(page, live_viewer, demo_synth):
    api = live_viewer.url
    frames = list(open_capture(demo_synth.day1))
    url = api.replace("http://", "ws://") + "/spaces/walk/live/stream"
    first = stream_frames(frames[:2], url, token=TOKEN, fps=0, color_format="png", close=False)
    assert first.fused == 2
    login(page)
    page.select_option("#space", "walk")
    page.wait_for_function("() => (document.body.dataset.live || '').split(':')[2] > 0")
    seq0, chunks0, apex0 = _live_state(page)
    assert chunks0 > 0 and apex0 is not None

    def more() -> None:  # the same device goes on: it resumes its session by id
        with connect(url, additional_headers=AUTH) as ws:
            ws.send(json.dumps({"type": "open", "session": first.session}))
            assert json.loads(ws.recv())["resumed"]
            for f in frames[2:]:
                ws.send(encode_frame(f, color_format="png"))
                while json.loads(ws.recv())["type"] not in ("fused", "dropped", "error"):
                    pass

    sender = threading.Thread(target=more)
    sender.start()
    sender.join(120)
    page.wait_for_function(
        "([s, n]) => window.insitu.live.seq > s && window.insitu.live.status?.fused === n",
        arg=[seq0, len(frames)],
        timeout=30_000,
    )
    page.wait_for_timeout(700)  # the last delta drawn
    seq1, chunks1, apex1 = _live_state(page)
    assert seq1 > seq0 and chunks1 >= chunks0
    assert np.linalg.norm(np.subtract(apex1, apex0)) > 0.05, "the device's frustum moved"
    np.testing.assert_allclose(apex1, frames[-1].T_world_cam[:3, 3], atol=1e-4)
    page.screenshot(path=str(ARTIFACTS / "viewer-live.png"))
    r = httpx.post(f"{api}/spaces/walk/live/close", headers=AUTH, timeout=120)
    assert r.status_code == 200, r.text
    page.wait_for_function("() => document.querySelector('#version').value === 'v000'")
    assert not page.errors, page.errors
    httpx.delete(f"{api}/spaces/walk", headers=AUTH)


def _watch_error_toasts(page) -> None:
    """Record every error message the page shows (they go after 12 s; the test is longer)."""
    page.evaluate(
        """() => {
          window.errorToasts = [];
          new MutationObserver((records) => {
            for (const r of records) for (const n of r.addedNodes)
              if (n.classList?.contains('error')) window.errorToasts.push(n.textContent);
          }).observe(document.getElementById('messages'), { childList: true });
        }"""
    )


def _drawn_chunks(page) -> dict[str, tuple[int, bool, list[int]]]:
    """Per live chunk drawn: (revision, painted with a heat answer, its vertex colours)."""
    return page.evaluate(
        """() => Object.fromEntries([...window.insitu.live.chunks].map(([k, m]) => [k,
             [m.userData.revision, m.userData.heated, Array.from(m.geometry.attributes.color.array)]]))"""
    )


def _server_heat(api: str, space: str, text: str) -> dict[str, tuple[int, list[int]]]:
    r = httpx.get(
        f"{api}/spaces/{space}/live/search/heat", params={"text": text}, headers=AUTH, timeout=60
    )
    assert r.status_code == 200, r.text
    return {
        ",".join(map(str, c["key"])): (c["revision"], list(base64.b64decode(c["colors"])))
        for c in r.json()["chunks"]
    }


def _meshed_seq(api: str, space: str, fused: int) -> int:
    """The server's mesh sequence number once the surface of all ``fused`` frames is meshed
    (the mesh trails fusion by up to one mesh interval, longer on a busy machine)."""
    deadline = time.monotonic() + 60
    while True:
        status = httpx.get(f"{api}/spaces/{space}/live", headers=AUTH).json()
        if status["meshed"] >= fused:
            return status["mesh_seq"]
        assert time.monotonic() < deadline, (
            f"the mesh never caught up with {fused} frames: {status}"
        )
        time.sleep(0.1)


def _wait_painted(page, api: str, space: str, fused: int) -> None:
    """Until the page draws the mesh of all ``fused`` frames and has painted every chunk of
    it with a heat answer made from a scene of those frames."""
    seq = _meshed_seq(api, space, fused)
    page.wait_for_function(
        """([n, want]) => {
          const l = window.insitu.live, s = window.insitu.state.search;
          const [seq, counts] = (document.body.dataset.liveHeat || '').split(':');
          const [painted, total] = (counts || '').split('/').map(Number);
          return s?.live && s.fused === n && l.status?.fused === n && l.seq >= want
            && Number(seq) === l.seq && total > 0 && painted === total;
        }""",
        arg=[fused, seq],
        timeout=30_000,
    )


def test_search_while_scanning_paints_the_growing_live_mesh(page, live_viewer, demo_synth):
    """A space being scanned, no version yet: the search box goes to the live scene, its
    heat map is painted on the live chunks (the server's colours, chunk by chunk), its
    objects ranked; more frames arrive and the map covers the new chunks; when the session
    closes, the new version is searched for the same text."""
    api = live_viewer.url
    frames = list(open_capture(demo_synth.day1))
    url = api.replace("http://", "ws://") + "/spaces/scan/live/stream"
    first = stream_frames(
        frames[:5], url, token=TOKEN, fps=0, color_format="png", feature_stride=1, close=False
    )
    objects = httpx.get(f"{api}/spaces/scan/live/objects", headers=AUTH).json()["data"]
    target = sorted(o["class_name"] for o in objects if not o["stuff"])[0]
    login(page)
    _watch_error_toasts(page)
    page.select_option("#space", "scan")
    page.wait_for_function("() => (document.body.dataset.live || '').split(':')[2] > 0")
    page.fill("#search-text", target)
    page.click("#search-go")
    # fps=0 may outrun the server's queue: a dropped frame is a normal answer, so the
    # counts below are the frames the server fused, not the frames sent
    fused = first.fused
    assert fused > 0
    _wait_painted(page, api, "scan", fused)
    assert page.locator("#results li .tag").first.inner_text() == target
    assert page.locator("#heat-legend").is_visible()
    drawn, served = _drawn_chunks(page), _server_heat(api, "scan", target)
    assert drawn and all(painted for _, painted, _ in drawn.values())
    for key, (revision, _, colors) in drawn.items():
        assert served[key] == (revision, colors), f"chunk {key} drawn as the server paints it"
    rgb = np.array([c for _, _, cs in drawn.values() for c in cs]).reshape(-1, 3)
    assert (rgb.max(1) - rgb.min(1) > 30).any(), "part of the surface is lit (not grey)"

    with connect(url, additional_headers=AUTH) as ws:  # the device goes on scanning
        ws.send(json.dumps({"type": "open", "session": first.session}))
        assert json.loads(ws.recv())["resumed"]
        for f in frames[5:]:
            ws.send(encode_frame(f, color_format="png"))
            while (kind := json.loads(ws.recv())["type"]) not in ("fused", "dropped", "error"):
                pass
            fused += kind == "fused"
    _wait_painted(page, api, "scan", fused)
    later, served = _drawn_chunks(page), _server_heat(api, "scan", target)
    assert set(later) - set(drawn), "the later frames added chunks"
    for key, (revision, _, colors) in later.items():
        assert served[key] == (revision, colors), f"chunk {key} drawn as the server paints it"
    page.screenshot(path=str(ARTIFACTS / "viewer-live-search.png"))

    r = httpx.post(f"{api}/spaces/scan/live/close", headers=AUTH, timeout=120)
    assert r.status_code == 200, r.text
    wait_mesh(page, f"/search/mesh?text={target}", timeout_ms=60_000)
    assert page.evaluate("() => window.insitu.state.search.live") is None
    assert page.evaluate("() => window.errorToasts") == []
    assert not page.errors, page.errors
    httpx.delete(f"{api}/spaces/scan", headers=AUTH)
