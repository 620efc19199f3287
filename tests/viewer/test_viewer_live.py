"""The viewer on a space being scanned: a device streams into it over the WebSocket (the
reference client against the real server) and the page's mesh grows chunk by chunk, the
device's frustum moves, and the closed session's version appears."""

from __future__ import annotations

import json
import threading

import httpx
import numpy as np
import pytest
from server_helpers import AUTH, TOKEN
from viewer_helpers import ARTIFACTS, login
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
