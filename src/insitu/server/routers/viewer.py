"""The web viewer: ``/`` (the page) and ``/static/...`` (its scripts, styles and the vendored
three.js), without auth. The page asks for the bearer token itself and then speaks the same
public ``/api/v1`` as any AR client; nothing here reads the store."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, HTMLResponse

from insitu.errors import NotFound

router = APIRouter(include_in_schema=False, tags=["viewer"])

STATIC = Path(str(files("insitu.server") / "static"))
"""The viewer's files (package data)."""

_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".png": "image/png",
    ".svg": "image/svg+xml",
    ".json": "application/json",
}
# The page and our own scripts change with the package; the vendored library does not.
_NO_CACHE = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}
_CACHE = {"Cache-Control": "public, max-age=86400", "X-Content-Type-Options": "nosniff"}


def static_file(rel: str) -> Path:
    """The file ``rel`` below :data:`STATIC`; :class:`NotFound` for anything else (``..``,
    absolute paths, folders, unknown types)."""
    root = STATIC.resolve()
    path = (root / rel).resolve()
    if not path.is_relative_to(root) or not path.is_file() or path.suffix not in _TYPES:
        raise NotFound(f"no viewer file {rel!r}")
    return path


@router.get("/", response_class=HTMLResponse)
def viewer_page() -> FileResponse:
    return FileResponse(static_file("index.html"), media_type=_TYPES[".html"], headers=_NO_CACHE)


@router.get("/static/{rel:path}")
def viewer_asset(rel: str) -> FileResponse:
    path = static_file(rel)
    headers = _CACHE if "vendor" in Path(rel).parts else _NO_CACHE
    return FileResponse(path, media_type=_TYPES[path.suffix], headers=headers)
