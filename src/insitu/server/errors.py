"""Errors to HTTP: one handler maps the :class:`~insitu.errors.InsituError` tree to status
codes; every error body is ``{"error": <kind>, "detail": <what was wrong>}`` and never a stack
trace (unexpected exceptions are logged here and answered with a generic 500)."""

from __future__ import annotations

import logging
import re
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

from insitu.errors import CaptureError, ConfigError, Conflict, InsituError, NotFound, ShapeError
from insitu.models.base import WeightsNotFound

log = logging.getLogger("insitu.server")


class Unauthorized(InsituError):
    """No or a wrong bearer token."""


class TooLarge(InsituError):
    """A request body (an upload) is over its size limit."""


class UnsupportedMedia(InsituError):
    """A body of a content type the route does not take."""


class BadArchive(CaptureError):
    """An uploaded archive is corrupt, of an unknown kind, or unsafe to extract."""


class Unavailable(InsituError):
    """The server cannot do this now (e.g. it is shutting down, or a model is missing)."""


# Most specific first: the first class an error is an instance of decides its status.
STATUS: tuple[tuple[type[BaseException], int], ...] = (
    (Unauthorized, 401),
    (TooLarge, 413),
    (UnsupportedMedia, 415),
    (WeightsNotFound, 503),
    (Unavailable, 503),
    (NotFound, 404),
    (Conflict, 409),
    (BadArchive, 422),
    (CaptureError, 422),
    (ShapeError, 422),
    (ConfigError, 422),
    (InsituError, 400),
)


def status_of(exc: BaseException) -> int:
    for cls, code in STATUS:
        if isinstance(exc, cls):
            return code
    return 500


def error_body(kind: str, detail: object) -> dict:
    return {"error": kind, "detail": detail}


def _insitu_error(request: Request, exc: Exception) -> JSONResponse:
    code = status_of(exc)
    headers = {"WWW-Authenticate": "Bearer"} if code == 401 else None
    ctx = getattr(request.app.state, "ctx", None)
    detail = without_server_paths(str(exc), ctx.settings.data_dir if ctx else None)
    return JSONResponse(error_body(type(exc).__name__, detail), code, headers=headers)


def without_server_paths(message: str, data_dir: Path | None) -> str:
    """``message`` with the server's own folders (data directory, home) cut out: a client
    has no business knowing where the server keeps its files. Paths inside an upload become
    relative to the capture, paths inside the data folder relative to it."""
    folders: list[tuple[Path, str]] = []
    if data_dir is not None:
        for data in dict.fromkeys((data_dir, data_dir.resolve())):
            uploads = data / ".server" / "uploads"
            message = re.sub(re.escape(str(uploads)) + r"/[0-9a-f]+/(extracted/)?", "", message)
            folders += [(uploads, "the uploads"), (data, "the data folder")]
    folders.append((Path.home(), "~"))
    for folder, name in folders:
        text = str(folder)
        if len(text) > 1 and text in message:
            message = message.replace(text + "/", "").replace(text, name)
    return message


def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    problems = []
    for err in exc.errors():
        loc = [str(p) for p in err.get("loc", ())]
        msg = err.get("msg", "invalid")
        if err.get("type") == "json_invalid":  # loc ends with the character offset
            reason = (err.get("ctx") or {}).get("error", "")
            loc, msg = loc[:1], f"{msg} at character {loc[-1]}" + (f" ({reason})" if reason else "")
        problems.append(f"{'.'.join(loc)}: {msg}" if loc else msg)
    return JSONResponse(
        error_body("ValidationError", "; ".join(problems) or "invalid request"), 422
    )


def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, HTTPException)
    kind = {404: "NotFound", 405: "MethodNotAllowed"}.get(exc.status_code, "HTTPError")
    return JSONResponse(
        error_body(kind, exc.detail), exc.status_code, headers=getattr(exc, "headers", None)
    )


INTERNAL = error_body("InternalError", "internal server error (details are in the server log)")


class CatchAll:
    """ASGI middleware: an unexpected exception is logged here and answered with a generic
    500 (Starlette's own last-resort handler re-raises into the server, which may reset the
    connection before the client reads the answer)."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception as exc:
            log.error("unexpected error on %s %s", scope["method"], scope["path"], exc_info=exc)
            if not started:  # else the response is cut short; nothing better can be done
                await JSONResponse(INTERNAL, 500)(scope, receive, send)


def install_error_handlers(app: FastAPI) -> None:
    """The one place where errors become HTTP responses (call before adding middleware)."""
    app.add_exception_handler(InsituError, _insitu_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(HTTPException, _http_error)
    app.add_middleware(CatchAll)
