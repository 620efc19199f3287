"""``insitu query`` asks the server that ``insitu serve`` runs on the same data directory (it
has the model and the scene loaded), and searches in its own process when none answers."""

from __future__ import annotations

import json
import os
import socket
import threading
import time

import pytest
import uvicorn
from server_helpers import API, TOKEN, settings_for

import insitu.spaces
from insitu.cli import local_server, main
from insitu.server import create_app


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def served(synth, data_dir, tmp_path):
    port = _free_port()
    app = create_app(settings_for(synth, data_dir), encoder_factory=lambda _: synth.encoder)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started
    token = tmp_path / "token"
    token.write_text(TOKEN)
    local_server.announce(data_dir, f"http://127.0.0.1:{port}", token)
    yield f"http://127.0.0.1:{port}"
    local_server.withdraw(data_dir)
    server.should_exit = True
    thread.join(10)


def _no_local_search(*args, **kwargs):
    raise AssertionError("searched in the CLI's own process")


def test_query_is_answered_by_the_running_server(served, data_dir, monkeypatch, capsys):
    import urllib.parse
    import urllib.request

    request = urllib.request.Request(
        f"{served}{API}/spaces/home/versions/v000/objects",
        headers={"Authorization": f"Bearer {TOKEN}"},
    )
    objects = json.loads(urllib.request.urlopen(request).read())["data"]
    key = next(o["key"] for o in objects if not o.get("stuff"))
    rename = urllib.request.Request(
        f"{served}{API}/spaces/home/versions/v000/objects/{urllib.parse.quote(key)}/rename",
        data=json.dumps({"name": "Joe's chair"}).encode(),
        headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"},
    )
    urllib.request.urlopen(rename).read()

    monkeypatch.setattr(insitu.spaces, "search", _no_local_search)
    args = ["query", "--data", str(data_dir), "home", "where is Joe's chair", "--version", "v000"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert f"1. Joe's chair ({key})" in out and "(by its name)" in out
    assert main([*args, "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["version"] == "v000" and got["objects"][0]["key"] == key
    # An error the server answers is the command's error.
    assert main(["query", "--data", str(data_dir), "hme", "a chair"]) == 1
    assert "did you mean 'home'" in capsys.readouterr().err


def test_a_dead_or_foreign_server_is_not_asked(data_dir, tmp_path):
    token = tmp_path / "token"
    token.write_text(TOKEN)
    local_server.announce(data_dir, "http://127.0.0.1:9", token)
    assert local_server.running_server(data_dir) is not None  # this process is alive
    assert local_server.search(data_dir, "home", "latest", "a chair", 3) is None  # not listening
    path = local_server.endpoint_path(data_dir)
    info = json.loads(path.read_text())
    path.write_text(json.dumps(info | {"pid": 2**22 + os.getpid()}))
    assert local_server.running_server(data_dir) is None
    local_server.withdraw(data_dir)
    assert path.exists()  # another process's file is left alone


def test_the_server_loads_its_default_search_encoder_when_it_starts(synth, tmp_path):
    # A first search then finds the text side loaded (the bridge's tokenizer took 35 ms of it).
    from fastapi.testclient import TestClient

    from insitu.server.app import WARM_THREAD
    from insitu.spaces import cached_encoder

    settings = settings_for(synth, tmp_path / "data", encoder="bridge:lite0")
    cached_encoder.cache_clear()  # what another test of this worker loaded does not count
    with TestClient(create_app(settings)):
        for t in threading.enumerate():
            if t.name == WARM_THREAD:
                t.join(60)
        before = cached_encoder.cache_info()
        cached_encoder("bridge:lite0", settings.device)
        assert cached_encoder.cache_info().hits == before.hits + 1
