"""Bearer-token auth: the token, where it is kept, and the dependencies every route but health
depends on (HTTP requests and WebSocket handshakes alike)."""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import stat
from pathlib import Path
from typing import Annotated

from fastapi import Depends, Request, WebSocket, WebSocketException, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from insitu.errors import ConfigError
from insitu.server.errors import Unauthorized
from insitu.server.settings import ServerSettings

log = logging.getLogger("insitu.server")

_bearer = HTTPBearer(auto_error=False, description="`Authorization: Bearer <token>`")


def _read_token(path: Path) -> str:
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("token file %s is accessible to other users; run: chmod 600 %s", path, path)
    token = path.read_text().strip()
    if len(token) < 16:
        raise ConfigError(f"{path}: the token in it is too short (at least 16 characters)")
    return token


def resolve_token(settings: ServerSettings) -> tuple[str, bool]:
    """The API token and whether it was generated now.

    Order: ``settings.token`` (``INSITU_TOKEN``); else the token file; else a new random
    token is written to the token file (created with mode 0600, never overwritten: if two
    servers start at once, the second reads the first one's token).
    """
    if settings.token:
        return settings.token, False
    path = settings.token_path
    if path.is_file():
        return _read_token(path), False
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(32)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return _read_token(path), False
    try:
        os.write(fd, (token + "\n").encode())
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            path.unlink()
        raise
    os.close(fd)
    return token, True


def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Dependency: the request carries ``Authorization: Bearer <the token>``."""
    if credentials is None:
        raise Unauthorized("missing bearer token: send the header 'Authorization: Bearer <token>'")
    expected: str = request.app.state.ctx.token
    if not secrets.compare_digest(credentials.credentials.encode(), expected.encode()):
        raise Unauthorized("invalid bearer token")


def require_socket_token(websocket: WebSocket) -> None:
    """Dependency of WebSocket routes: the handshake carries ``Authorization: Bearer <the
    token>``, as every HTTP request does; else the handshake is refused (HTTP 403)."""
    scheme, _, value = websocket.headers.get("authorization", "").partition(" ")
    expected: str = websocket.app.state.ctx.token
    if scheme.lower() != "bearer" or not secrets.compare_digest(
        value.strip().encode(), expected.encode()
    ):
        raise WebSocketException(status.WS_1008_POLICY_VIOLATION, "missing or invalid bearer token")
