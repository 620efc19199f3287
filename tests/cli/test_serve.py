"""``insitu serve``: what it tells the user on start (uvicorn itself is not started here)."""

from __future__ import annotations

import logging

import uvicorn

from insitu.cli import main


def test_serve_prints_the_viewer_and_api_addresses(tmp_path, monkeypatch, caplog):
    ran = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: ran.update(kw))
    with caplog.at_level(logging.INFO, logger="insitu.server"):
        rc = main(["serve", "--data", str(tmp_path / "data"), "--port", "8765"])
    assert rc == 0 and ran["port"] == 8765 and ran["host"] == "127.0.0.1"
    said = caplog.text
    assert "viewer on http://127.0.0.1:8765/ " in said
    assert "http://127.0.0.1:8765/api/v1/docs" in said
