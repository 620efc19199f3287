"""Auth on every route but health, the token file, CORS, binding, settings, archive limits."""

from __future__ import annotations

import io
import logging
import re
import zipfile
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from server_helpers import API, client_for, settings_for

from insitu.cli import build_parser
from insitu.cli.serve_cmd import settings_from_args
from insitu.server import ServerSettings, bind_warning, create_app
from insitu.server.archive import ArchiveLimits, capture_root, extract_archive
from insitu.server.errors import BadArchive

PUBLIC = {f"{API}/health", f"{API}/docs", "/"}


def test_every_route_but_health_needs_the_token(shared_client):
    routes = [(m, p) for p, item in shared_client.app.openapi()["paths"].items() for m in item]
    routes.append(("get", f"{API}/openapi.json"))
    checked = 0
    for method, template in routes:
        if template in PUBLIC:
            continue
        path = re.sub(r"\{[^}]+\}", "x", template)
        for auth in ("", "Bearer wrong-token-wrong-token"):
            r = shared_client.request(method, path, headers={"Authorization": auth})
            assert r.status_code == 401, (method, template, r.status_code)
            assert r.headers["WWW-Authenticate"] == "Bearer"
        checked += 1
    assert checked >= 27
    assert shared_client.get(f"{API}/health", headers={"Authorization": ""}).status_code == 200


def test_the_token_is_generated_once_with_mode_0600(synth, tmp_path, caplog):
    settings = settings_for(synth, tmp_path / "data", token=None)
    caplog.set_level(logging.WARNING, logger="insitu.server")
    with TestClient(create_app(settings)) as c:
        path = tmp_path / "data" / ".server" / "token"
        token = path.read_text().strip()
        assert path.stat().st_mode & 0o777 == 0o600 and len(token) >= 32
        r = c.get(f"{API}/spaces", headers={"Authorization": f"Bearer {token}"})
        assert r.status_code == 200
    assert sum(token in rec.getMessage() for rec in caplog.records) == 1
    caplog.clear()
    with TestClient(create_app(settings)) as c:  # the second start reads it, says nothing
        assert (
            c.get(f"{API}/spaces", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        )
    assert not any(token in rec.getMessage() for rec in caplog.records)


def test_the_token_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("INSITU_TOKEN", "from-the-environment-123")
    monkeypatch.setenv("INSITU_DATA", str(tmp_path / "d"))
    monkeypatch.setenv("INSITU_CORS_ORIGINS", "http://a.test, http://b.test")
    monkeypatch.setenv("INSITU_PORT", "4000")
    s = ServerSettings()
    assert (s.token, s.port, s.data_dir) == ("from-the-environment-123", 4000, tmp_path / "d")
    assert s.cors_origins == ["http://a.test", "http://b.test"]
    with pytest.raises(ValueError, match="at least 16"):
        ServerSettings(token="short")


def test_cli_flags_override_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("INSITU_PORT", "4000")
    args = build_parser().parse_args(
        ["serve", "--data", str(tmp_path), "--port", "5000", "--cors", "http://x.test"]
    )
    s = settings_from_args(args)
    assert (s.port, s.cors_origins, s.host, s.demo) == (5000, ["http://x.test"], "127.0.0.1", False)


def test_cors_is_off_by_default_and_configurable(synth, tmp_path):
    preflight = {
        "Origin": "http://viewer.test",
        "Access-Control-Request-Method": "GET",
        "Access-Control-Request-Headers": "authorization",
    }
    with client_for(synth, tmp_path / "a") as c:
        r = c.options(f"{API}/spaces", headers=preflight)
        assert "access-control-allow-origin" not in r.headers
        r = c.get(f"{API}/spaces", headers={"Origin": "http://viewer.test"})
        assert "access-control-allow-origin" not in r.headers
    with client_for(synth, tmp_path / "b", cors_origins=["http://viewer.test"]) as c:
        r = c.options(f"{API}/spaces", headers=preflight)
        assert r.headers["access-control-allow-origin"] == "http://viewer.test"
        r = c.get(f"{API}/spaces", headers={"Origin": "http://viewer.test"})
        assert r.headers["access-control-allow-origin"] == "http://viewer.test"
        exposed = r.headers["access-control-expose-headers"].lower()
        assert "x-vertex-count" in exposed and "x-missing-keys" in exposed
        r = c.get(f"{API}/spaces", headers={"Origin": "http://evil.test"})
        assert "access-control-allow-origin" not in r.headers


@pytest.mark.parametrize(
    ("host", "warns"),
    [
        ("127.0.0.1", False),
        ("localhost", False),
        ("::1", False),
        ("127.0.0.5", False),
        ("0.0.0.0", True),
        ("::", True),
        ("192.168.1.20", True),
        ("myhost.lan", True),
    ],
)
def test_binding_beyond_loopback_warns(host, warns):
    message = bind_warning(host)
    assert (message is not None) == warns
    if host in ("0.0.0.0", "::"):
        assert "ALL network interfaces" in message
    assert ServerSettings().host == "127.0.0.1"


def test_the_docs_page_works_offline(shared_client):
    page = shared_client.get(f"{API}/docs", headers={"Authorization": ""}).text
    assert "openapi.json" in page
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", page)  # nothing from a CDN
    schema = shared_client.get(f"{API}/openapi.json").json()
    assert schema["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    assert (
        "float16"
        in schema["paths"][f"{API}/spaces/{{space}}/versions/{{version}}/search/relevance"]["get"][
            "description"
        ]
    )


def test_no_pickle_in_the_server():
    src = Path(__file__).parents[2] / "src" / "insitu" / "server"
    for path in src.rglob("*.py"):
        text = path.read_text()
        assert not re.search(r"^\s*(import|from)\s+(pickle|cPickle|dill|joblib)\b", text, re.M), (
            path
        )
        assert "allow_pickle=True" not in text, path


def _zip(entries: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return buf.getvalue()


def test_extraction_stays_inside_and_finds_the_capture(tmp_path):
    archive = tmp_path / "a.zip"
    archive.write_bytes(_zip({"scan/x/a.txt": b"a", "scan/x/b/c.txt": b"c", "__MACOSX/._a": b""}))
    kind = extract_archive(archive, tmp_path / "out")
    assert kind == "zip"
    assert capture_root(tmp_path / "out") == tmp_path / "out" / "scan" / "x"
    files = sorted(
        str(p.relative_to(tmp_path / "out")) for p in (tmp_path / "out").rglob("*") if p.is_file()
    )
    assert files == ["scan/x/a.txt", "scan/x/b/c.txt"]


def test_a_refused_archive_leaves_nothing(tmp_path):
    archive = tmp_path / "a.zip"
    archive.write_bytes(_zip({"ok.txt": b"fine", "zeros": b"\0" * 200_000}))
    with pytest.raises(BadArchive, match="zip bomb"):
        extract_archive(archive, tmp_path / "out", ArchiveLimits(max_ratio=10))
    assert not (tmp_path / "out").exists()
    with pytest.raises(BadArchive, match="limit of 1000 bytes"):
        extract_archive(archive, tmp_path / "out", ArchiveLimits(max_bytes=1000, max_ratio=1e6))
