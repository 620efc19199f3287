"""Capture uploads: the request body streamed to disk under a size limit, extracted safely,
and checked (every frame read) before any job or version exists.

Uploads live in ``<data>/.server/uploads/<id>/`` until their processing job ends; a folder
whose job is gone or finished (a crash) is removed when the server starts.
"""

from __future__ import annotations

import contextlib
import json
import re
import shutil
import uuid
from collections.abc import Awaitable, Callable, MutableMapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import anyio
import numpy as np
from fastapi import Request
from starlette.formparsers import MultiPartException, MultiPartParser

from insitu.capture import CaptureOptions, open_capture
from insitu.capture.base import check_camera
from insitu.capture.imageio import image_limits
from insitu.errors import CaptureError, InsituError
from insitu.server.archive import ArchiveLimits, capture_root, extract_archive
from insitu.server.errors import TooLarge, UnsupportedMedia, error_body

ARCHIVE_TYPES = (
    "application/zip",
    "application/x-zip-compressed",
    "application/x-tar",
    "application/gzip",
    "application/x-gzip",
    "application/x-bzip2",
    "application/x-xz",
    "application/octet-stream",
)
"""Content types of a raw archive body (besides ``multipart/form-data`` with a ``file``)."""

_UPLOAD_PATH = re.compile(r"^/api/v1/spaces/[^/]+/versions/?$")
_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")

Scope = MutableMapping[str, Any]
ASGIApp = Callable[[Scope, Callable, Callable], Awaitable[None]]


class BodyLimit:
    """ASGI middleware: refuse bodies over the limit (413), by ``Content-Length`` up front and
    by counting while the body is read (chunked uploads). Uploads get their own, larger limit."""

    def __init__(self, app: ASGIApp, *, max_body: int, max_upload: int) -> None:
        self.app, self.max_body, self.max_upload = app, max_body, max_upload

    async def __call__(self, scope: Scope, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        upload = scope["method"] == "POST" and bool(_UPLOAD_PATH.match(scope["path"]))
        limit = self.max_upload if upload else self.max_body
        what = "an upload" if upload else "a request body"
        declared = dict(scope.get("headers", ())).get(b"content-length")
        if declared is not None:
            try:
                too_big = int(declared) > limit
            except ValueError:
                await _reply(send, 400, "BadRequest", "invalid Content-Length header")
                return
            if too_big:
                await _reply(send, 413, "TooLarge", f"{what} is limited to {limit} bytes")
                return
        if not upload and declared is None:
            # A small body without a length (chunked): read it here, so that going over the
            # limit is a 413 from us, not a parse error from the route's body reader.
            received, size, more = [], 0, True
            while more:
                message = await receive()
                if message["type"] != "http.request":
                    received.append(message)
                    break
                size += len(message.get("body", b""))
                if size > limit:
                    await _reply(send, 413, "TooLarge", f"{what} is limited to {limit} bytes")
                    return
                received.append(message)
                more = message.get("more_body", False)

            async def replay() -> dict:
                return received.pop(0) if received else await receive()

            await self.app(scope, replay, send)
            return
        seen = 0

        async def limited() -> dict:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise TooLarge(f"{what} is limited to {limit} bytes")
            return message

        await self.app(scope, limited, send)


async def _reply(send: Callable, status: int, kind: str, detail: str) -> None:
    body = json.dumps(error_body(kind, detail)).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def new_upload_dir(uploads: Path) -> tuple[str, Path]:
    upload_id = uuid.uuid4().hex
    folder = uploads / upload_id
    folder.mkdir(parents=True)
    return upload_id, folder


async def receive_archive(request: Request, dest: Path) -> str:
    """Write the request's archive to ``dest``; return the client's file name (or ``""``).

    A raw body of one of :data:`ARCHIVE_TYPES`, or ``multipart/form-data`` with one file field
    ``file``. The size limit is enforced by :class:`BodyLimit` while the body streams in.
    """
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "multipart/form-data":
        return await _receive_multipart(request, dest)
    if ctype not in ARCHIVE_TYPES:
        raise UnsupportedMedia(
            f"upload a zip or tar archive as the body (Content-Type one of {', '.join(ARCHIVE_TYPES)}) "
            f"or as the field 'file' of multipart/form-data; got {ctype or 'no Content-Type'!r}"
        )
    async with await anyio.open_file(dest, "xb") as f:
        async for chunk in request.stream():
            await f.write(chunk)
    name = request.query_params.get("filename", "")
    return name


async def _receive_multipart(request: Request, dest: Path) -> str:
    parser = MultiPartParser(request.headers, request.stream(), max_files=1, max_fields=20)
    try:
        form = await parser.parse()
    except MultiPartException as exc:
        raise CaptureError(f"malformed multipart upload: {exc.message}") from None
    try:
        upload = form.get("file")
        if upload is None or isinstance(upload, str):
            raise CaptureError("multipart upload: the archive must be the file field 'file'")
        with open(dest, "xb") as out:
            await anyio.to_thread.run_sync(shutil.copyfileobj, upload.file, out, 1 << 20)
        return upload.filename or ""
    finally:
        await form.close()


@dataclass(frozen=True)
class CaptureLimits:
    """Limits of one uploaded capture's check (the server's settings)."""

    max_image_pixels: int = 2048 * 2048
    max_total_pixels: int = 20_000_000_000
    max_frames: int = 50_000


def prepare_capture(
    archive: Path,
    folder: Path,
    *,
    filename: str,
    limits: ArchiveLimits,
    options: CaptureOptions,
    format: str | None,
    capture_limits: CaptureLimits | None = None,
) -> tuple[Path, dict]:
    """Extract ``archive`` into ``folder`` and read every frame of the capture in it.

    Every image's size is checked from its header before it is decoded (pixels per image and
    per capture), the frame count before the first frame is read, and every frame's camera
    (finite intrinsics, focal length > 0, principal point near the centre of its image, one
    resolution throughout). Messages name files relative to the capture, never the server's
    folders.

    Returns:
        The capture's folder and a summary (format, frames, frames skipped).

    Raises:
        BadArchive: see :mod:`insitu.server.archive`.
        CaptureError: no known format, a corrupt frame, a bad pose or camera, a limit
            exceeded, no usable frame.
    """
    try:
        return _prepare(archive, folder, filename, limits, options, format, capture_limits)
    except InsituError as exc:
        raise scrub_paths(exc, folder) from None


def scrub_paths(exc: InsituError, folder: Path) -> InsituError:
    """The error with the upload folder's path cut from its message (relative names stay)."""
    message = str(exc)
    for prefix in (folder / "extracted", folder):
        message = message.replace(f"{prefix}/", "").replace(str(prefix), ".")
    if message == str(exc):
        return exc
    clean = type(exc)(message)
    clean.__cause__ = None
    return clean


def _prepare(archive, folder, filename, limits, options, format, capture_limits):
    cl = capture_limits or CaptureLimits()
    extracted = folder / "extracted"
    extract_archive(archive, extracted, limits)
    archive.unlink()
    root = capture_root(extracted)
    if root == extracted:  # files at the archive's top: name the capture after the upload
        stem = _SAFE_NAME.sub("-", Path(filename).name.split(".")[0]).strip("-.") or "capture"
        root = extracted.rename(folder / stem[:64])
    with image_limits(cl.max_image_pixels, cl.max_total_pixels):
        reader = open_capture(root, options, format=format)
        if len(reader) > cl.max_frames:
            raise CaptureError(
                f"capture {root.name!r} has {len(reader)} frames, over the limit of "
                f"{cl.max_frames} per upload (use stride or max_frames)"
            )
        frames = valid = 0
        sizes: tuple | None = None
        for frame in reader:  # decodes every image and checks every pose: errors name the file
            where = f"{root.name}: frame {frame.index}"
            check_camera(frame, where, principal_point=True)  # adds the frame's name
            if sizes is None:
                sizes = (frame.depth_hw, frame.color_hw)
            elif (frame.depth_hw, frame.color_hw) != sizes:
                where += f" ({frame.name})" if frame.name else ""
                raise CaptureError(
                    f"{where}: depth {_wh(frame.depth_hw)} and colour {_wh(frame.color_hw)}, "
                    f"while the first frame has depth {_wh(sizes[0])} and colour {_wh(sizes[1])}: "
                    "a capture has one resolution throughout"
                )
            frames += 1
            valid += int(np.count_nonzero(frame.depth > 0))
            frame = None  # type: ignore[assignment]  # freed before the next is decoded
    if frames == 0:
        raise CaptureError(f"capture {root.name!r}: every frame was skipped, nothing to process")
    if valid == 0:
        raise CaptureError(f"capture {root.name!r}: no frame has any valid depth")
    summary = {"format": reader.format_name, "frames": frames, "skipped": reader.skipped.count}
    return root, summary


def _wh(hw: tuple[int, int]) -> str:
    return f"{hw[1]} x {hw[0]}"


def remove_upload(folder: Path) -> None:
    with contextlib.suppress(OSError):
        shutil.rmtree(folder)
