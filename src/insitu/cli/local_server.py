"""A server that ``insitu serve`` runs on this machine, found by the commands that can use it.

``insitu serve`` writes ``<data>/.server/endpoint.json`` (its URL and process id) while it
runs; ``insitu query`` then asks it instead of loading torch, the encoder and the scene in a
process of its own (seconds), when the server serves the same data directory, its process
is alive and it answers. Only the Python standard library is imported here:
the point is to answer before torch could even load.
"""

from __future__ import annotations

import json
import os
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

ENDPOINT_FILE = "endpoint.json"
SERVER_DIR = ".server"  # insitu.server.settings.SERVER_DIR (not imported: it loads FastAPI)


def endpoint_path(data_dir: Path) -> Path:
    return Path(data_dir) / SERVER_DIR / ENDPOINT_FILE


def announce(data_dir: Path, url: str, token_path: Path) -> Path:
    """Write the endpoint file of the server this process runs (atomically)."""
    path = endpoint_path(data_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"url": url, "pid": os.getpid(), "token_file": str(token_path)}))
    os.replace(tmp, path)
    return path


def withdraw(data_dir: Path) -> None:
    """Remove the endpoint file if it is this process's."""
    path = endpoint_path(data_dir)
    try:
        if json.loads(path.read_text()).get("pid") == os.getpid():
            path.unlink()
    except (OSError, ValueError):
        pass


def _alive(pid: object) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def running_server(data_dir: Path) -> tuple[str, str] | None:
    """(API base URL, token) of a live server of ``data_dir``, or None."""
    try:
        info = json.loads(endpoint_path(data_dir).read_text())
        token = Path(info["token_file"]).read_text().strip()
        url = str(info["url"]).rstrip("/")
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not _alive(info.get("pid")) or not token:
        return None
    return f"{url}/api/v1", token


def get_json(base: str, token: str, path: str, params: dict, timeout_s: float) -> dict:
    """GET ``base + path`` with the token; raises OSError (URLError, timeouts) or ValueError."""
    query = urllib.parse.urlencode(params)
    request = urllib.request.Request(
        f"{base}{path}?{query}", headers={"Authorization": f"Bearer {token}"}
    )
    with urllib.request.urlopen(request, timeout=timeout_s) as response:
        return json.loads(response.read())


def search(data_dir: Path, space: str, version: str, text: str, top_k: int) -> dict | None:
    """The server's search result (``SearchPublic``), or None when no server of this data
    directory answers (then the caller searches in its own process). An error the server
    answers (unknown space, ...) is raised as :class:`~insitu.errors.InsituError` text."""
    found = running_server(data_dir)
    if found is None:
        return None
    base, token = found
    path = f"/spaces/{urllib.parse.quote(space)}/versions/{urllib.parse.quote(version)}/search"
    try:
        return get_json(base, token, path, {"text": text, "top_k": top_k}, timeout_s=30.0)
    except urllib.error.HTTPError as exc:
        from insitu.errors import InsituError

        try:
            detail = json.loads(exc.read()).get("detail")
        except ValueError:
            detail = None
        if exc.code in (401, 403):
            return None  # another token now: search here instead
        raise InsituError(str(detail or exc)) from None
    except (OSError, ValueError):
        return None  # not listening (any more), or not an insitu server: search here
