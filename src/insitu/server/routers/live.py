"""Live capture: ``/spaces/{space}/live/stream`` (WebSocket) takes a device's frames; the
HTTP routes under ``/spaces/{space}/live`` show the session while it runs (status, mesh
deltas, objects, search) and close or discard it. The wire protocol: docs/live-protocol.md.
"""

from __future__ import annotations

import asyncio
import base64
import dataclasses
import json
import logging
import shutil
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Query, Response, WebSocket, WebSocketDisconnect, status
from starlette.concurrency import run_in_threadpool

from insitu.errors import CaptureError, ConfigError, Conflict, InsituError, NotFound
from insitu.live.protocol import PROTOCOL, LiveSetup
from insitu.live.record import recorded_sessions
from insitu.live.registry import LiveSessions
from insitu.live.session import LiveConfig, LiveSession
from insitu.models.registry import full_spec, weights_sha256
from insitu.server.auth import require_socket_token
from insitu.server.context import Ctx, ServerContext
from insitu.server.errors import without_server_paths
from insitu.server.schemas import (
    LiveHeatChunkPublic,
    LiveHeatPublic,
    LiveRankedObjectPublic,
    LiveSearchPublic,
)
from insitu.spaces import load_vocabulary

log = logging.getLogger("insitu.server")

router = APIRouter(prefix="/spaces/{space}/live", tags=["live"])
sessions_router = APIRouter(prefix="/live", tags=["live"])
socket_router = APIRouter(tags=["live"], dependencies=[Depends(require_socket_token)])

OPEN_TIMEOUT_S = 30.0
CLOSE_CODES = {CaptureError: 4422, ConfigError: 4422, NotFound: 4404, Conflict: 4409}
"""WebSocket close codes of a refused ``open`` (4000 + the HTTP status of the same error)."""


def live_sessions(ctx: ServerContext) -> LiveSessions:
    """The server's live sessions (made on first use; closed with the server)."""
    if ctx.live is None:
        ctx.live = LiveSessions(lambda s: _finish(ctx, s))
    return ctx.live


def _finish(ctx: ServerContext, session: LiveSession):
    """Close ``session`` into a version; it stays listed until the version is stored (a
    viewer that sees it go finds the version)."""
    try:
        with ctx.locks.write(session.space):
            v = session.finish(ctx.store)
    finally:
        if session.closed:
            live_sessions(ctx).remove(session)
    log.info("live %s closed into %s/%s", session.id, v.space, v.name)
    return v


def shutdown_live(ctx: ServerContext) -> None:
    """Server shutdown: every open session is closed into a version (nothing fused is lost)."""
    if ctx.live is None:
        return
    for session in ctx.live.close_all():
        try:
            _finish(ctx, session)
        except Conflict:
            pass  # nothing fused
        except Exception:
            log.exception("live %s: closing at shutdown failed", session.id)


def _new_session(ctx: ServerContext, space: str, setup: LiveSetup) -> LiveSession:
    s = ctx.settings
    spec = s.encoder
    versions = ctx.store.list_versions(space) if _exists(ctx, space) else []
    if versions:  # the space's own encoder, so that search, learning and diff compare alike
        spec = versions[-1].manifest.get("encoder_spec") or spec
    full = full_spec(spec)
    encoder = ctx.encoder_for(spec)
    if full.partition(":")[0] != encoder.name.partition(":")[0]:
        full = None  # a test's encoder: only its embedding space's name is kept
    opts = dataclasses.replace(ctx.process_options(), encoder=spec)
    return _start(
        ctx,
        lambda: LiveSession(
            space,
            setup,
            opts,
            encoder,
            load_vocabulary(opts.vocabulary_file),
            s.server_dir / "live",
            config=_live_config(ctx),
            spec=full,
            weights=weights_sha256(full) if full else None,
        ),
    )


def _live_config(ctx: ServerContext) -> LiveConfig:
    s = ctx.settings
    return LiveConfig(
        queue_frames=s.live_queue_frames,
        resume_s=s.live_resume_s,
        max_image_pixels=s.max_image_pixels,
    )


def _start(ctx: ServerContext, make, *, warm_up: bool = True) -> LiveSession:
    session = make()
    try:
        live_sessions(ctx).add(session)
        if warm_up:
            session.warm_up()
    except BaseException:
        live_sessions(ctx).remove(session)
        session.discard()
        raise
    return session


def recover_live(ctx: ServerContext) -> list[LiveSession]:
    """Server start: rebuild the live sessions a crashed server left unfinished (their
    recorded frames are fused again in the background; a device resumes with its session
    id, or the session is closed into a version after ``live_resume_s`` like any whose
    device went away). A session whose version was stored already (the crash came after)
    is only cleaned up; one that cannot be rebuilt is left on disk, with a warning."""
    root = ctx.settings.server_dir / "live"
    out = []
    for record in recorded_sessions(root):
        folder = root / record.id
        if _stored_already(ctx, record):
            log.info("live %s: its version is stored already; removing its frames", record.id)
            shutil.rmtree(folder, ignore_errors=True)
            continue
        try:
            if not _exists(ctx, record.space):
                ctx.store.create_space(record.space)
            opts = dataclasses.replace(
                ctx.process_options(),
                encoder=record.encoder,
                fusion=record.fusion,
                vocabulary_file=record.vocabulary_file,
            )
            session = _start(
                ctx,
                lambda r=record, o=opts: LiveSession(
                    r.space,
                    r.setup,
                    o,
                    ctx.encoder_for(r.encoder),
                    load_vocabulary(o.vocabulary_file),
                    root,
                    config=_live_config(ctx),
                    spec=r.spec,
                    weights=r.weights,
                    session_id=r.id,
                ),
                warm_up=False,  # fusing its recorded frames again warms the encoder up
            )
        except InsituError as exc:
            log.warning(
                "live %s: not rebuilt (%s); its frames are kept in %s", record.id, exc, folder
            )
            continue
        log.info("live %s: rebuilding the unfinished session of %r", session.id, session.space)
        out.append(session)
    return out


def _stored_already(ctx: ServerContext, record) -> bool:
    if not _exists(ctx, record.space):
        return False
    path = f"live:{record.id}"
    return any(
        (v.manifest.get("capture") or {}).get("path") == path
        for v in ctx.store.list_versions(record.space)
    )


def _exists(ctx: ServerContext, space: str) -> bool:
    return any(sp.name.lower() == space.lower() for sp in ctx.store.list_spaces())


async def _open(ctx: ServerContext, space: str, msg: Any) -> tuple[LiveSession, bool]:
    if not isinstance(msg, dict) or msg.get("type") != "open":
        raise CaptureError('the first message must be {"type": "open", ...}')
    if msg.get("protocol", PROTOCOL) != PROTOCOL:
        raise CaptureError(f"open.protocol: this server speaks {PROTOCOL!r}")
    if msg.get("session"):
        session = live_sessions(ctx).resume(space, str(msg["session"]))
        await run_in_threadpool(session.wait_restored)  # rebuilt after a crash: replayed
        return session, True
    setup = LiveSetup.from_message(msg)
    if not _exists(ctx, space):
        ctx.store.create_space(space)  # as an upload does; checks the name
    return await run_in_threadpool(_new_session, ctx, space, setup), False


@socket_router.websocket("/spaces/{space}/live/stream")
async def live_stream(websocket: WebSocket, space: str) -> None:
    """A device's session: an ``open`` message, then binary frames; see docs/live-protocol.md."""
    ctx: ServerContext = websocket.app.state.ctx
    await websocket.accept()
    try:
        first = json.loads(await asyncio.wait_for(websocket.receive_text(), OPEN_TIMEOUT_S))
        session, resumed = await _open(ctx, space, first)
    except (TimeoutError, json.JSONDecodeError, KeyError, InsituError) as exc:
        code = next((c for t, c in CLOSE_CODES.items() if isinstance(exc, t)), 4400)
        detail = without_server_paths(str(exc), ctx.settings.data_dir) or "no open message"
        kind = type(exc).__name__ if isinstance(exc, InsituError) else "CaptureError"
        await _send_quietly(
            websocket, {"type": "error", "index": None, "error": kind, "detail": detail}
        )
        await websocket.close(code=code, reason=detail[:120])
        return
    except WebSocketDisconnect:
        return
    loop = asyncio.get_running_loop()
    outbox: asyncio.Queue[dict] = asyncio.Queue()

    def send(msg: dict) -> None:  # from the session's threads
        loop.call_soon_threadsafe(outbox.put_nowait, msg)

    session.attach(send)
    await websocket.send_json(
        {
            "type": "session",
            "session": session.id,
            "space": session.space,
            "resumed": resumed,
            "protocol": PROTOCOL,
            "encoder": session.encoder.name,
            "voxel_size_m": session.opts.fusion.voxel_size_m,
            "fused": session.counts.fused,
            "last_index": session.last_index,
            "queue_frames": session.config.queue_frames,
        }
    )
    sender = asyncio.create_task(_pump(websocket, outbox))
    try:
        await _receive(websocket, ctx, session, outbox)
    except WebSocketDisconnect:
        pass
    finally:
        session.detach(send)
        sender.cancel()


async def _pump(websocket: WebSocket, outbox: asyncio.Queue) -> None:
    while True:
        msg = await outbox.get()
        await _send_quietly(websocket, msg)


async def _send_quietly(websocket: WebSocket, msg: dict) -> None:
    try:
        await websocket.send_json(msg)
    except (WebSocketDisconnect, RuntimeError):
        pass


async def _receive(
    websocket: WebSocket, ctx: ServerContext, session: LiveSession, outbox: asyncio.Queue
) -> None:
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            raise WebSocketDisconnect(message.get("code", 1000))
        if message.get("bytes") is not None:
            reply = session.submit(message["bytes"])
            if reply is not None:
                outbox.put_nowait(reply)
            continue
        try:
            msg = json.loads(message.get("text") or "")
            kind = msg.get("type") if isinstance(msg, dict) else None
        except json.JSONDecodeError:
            kind = None
        if kind == "close":
            await _close(websocket, ctx, session, outbox)
            return
        if kind == "stats":
            outbox.put_nowait(session.stats())
        elif kind == "ping":
            outbox.put_nowait({"type": "pong"})
        else:
            outbox.put_nowait(
                {
                    "type": "error",
                    "index": None,
                    "error": "CaptureError",
                    "detail": "text messages are JSON objects of type close, stats or ping; "
                    "frames are binary messages",
                }
            )


async def _close(
    websocket: WebSocket, ctx: ServerContext, session: LiveSession, outbox: asyncio.Queue
) -> None:
    try:
        v = await run_in_threadpool(_finish, ctx, session)
        reply = {"type": "closed", "space": v.space, "version": v.name, "n_objects": v.n_objects}
    except InsituError as exc:
        detail = without_server_paths(str(exc), ctx.settings.data_dir)
        reply = {"type": "error", "index": None, "error": type(exc).__name__, "detail": detail}
    await asyncio.sleep(0)  # let the worker's last messages reach the outbox first
    while not outbox.empty():
        await _send_quietly(websocket, outbox.get_nowait())
    stats = session.stats()
    await _send_quietly(websocket, stats)
    await _send_quietly(websocket, reply)
    await websocket.close(code=1000)


# --------------------------------------------------------------------------- HTTP routes
Text = Annotated[str, Query(min_length=1, max_length=500, description="What to look for.")]


@sessions_router.get("", summary="Live sessions now running")
def list_live_sessions(ctx: Ctx) -> dict:
    """The status of every live session (one per space at most): what a viewer polls to
    notice that a space is being scanned."""
    data = [s.status() for s in live_sessions(ctx).list()]
    return {"data": data, "count": len(data)}


@router.get("", summary="Live session: status")
def live_status(space: str, ctx: Ctx) -> dict:
    """Counts, the feature stride, the mesh sequence number, and the device's newest pose
    (camera-to-world, OpenCV axes) with its depth intrinsics: where to draw its frustum."""
    return live_sessions(ctx).get(space).status()


def _b64(a: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode()


@router.get("/mesh", summary="Live session: mesh deltas")
def live_mesh(
    space: str,
    ctx: Ctx,
    since: Annotated[
        int, Query(ge=0, description="The `seq` of the last answer (0: everything).")
    ] = 0,
) -> dict:
    """The chunks meshed again since `since`: each replaces the chunk of the same key.
    Per chunk: `vertices` (little-endian float32 x, y, z, metres, world), `faces`
    (little-endian uint32 vertex indices, 3 per face), `colors` (uint8 r, g, b per vertex),
    base64. An empty chunk (no faces) clears what was drawn there."""
    session = live_sessions(ctx).get(space)
    seq = session.mesh.seq
    chunks = [
        {
            "key": list(c.key),
            "revision": c.revision,
            "n_vertices": c.mesh.n_vertices,
            "n_faces": c.mesh.n_faces,
            "vertices": _b64(c.mesh.vertices, "<f4"),
            "faces": _b64(c.mesh.faces, "<u4"),
            "colors": _b64(c.mesh.colors, "u1"),
        }
        for c in session.mesh.since(since)
        if c.revision <= seq
    ]
    return {"seq": seq, "chunks": chunks, "pose": session.status()["pose"]}


@router.get("/objects", summary="Live session: objects so far")
def live_objects(space: str, ctx: Ctx) -> dict:
    """The objects of the scene fused so far (built on request; again only after new frames)."""
    scene = live_sessions(ctx).get(space).scene()
    data = [
        {
            "key": o.key,
            "class_name": o.class_name,
            "stuff": o.stuff,
            "n_voxels": o.n_voxels,
            "centroid": np.round(o.centroid, 4).tolist(),
            "bbox_min": np.round(o.bbox_min, 4).tolist(),
            "bbox_max": np.round(o.bbox_max, 4).tolist(),
            "score": round(float(o.score), 5),
        }
        for o in scene.objects
    ]
    return {"data": data, "count": len(data), "vertex_count": scene.mesh.n_vertices}


def _live_search(space: str, text: str, ctx: ServerContext, top_k: int, *, heat: bool):
    session = live_sessions(ctx).get(space)
    found = session.search(text, heat=heat)
    result, objects = found.result, {o.key: o for o in found.scene.objects}
    low, high = result.heat_range()
    fields = {
        "space": session.space,
        "session": session.id,
        "fused": found.fused,
        "text": result.text,
        "negatives": result.negatives,
        "objects": [
            LiveRankedObjectPublic(
                **r.to_dict(),
                **{k: v for k, v in objects[r.key].to_dict().items() if k in _WHERE},
            )
            for r in result.objects[:top_k]
        ],
        "vertex_count": len(result.relevance),
        "heat_low": low,
        "heat_high": high,
    }
    if not heat:
        return LiveSearchPublic(**fields)
    chunks = [
        LiveHeatChunkPublic(
            key=list(c.key),
            revision=c.revision,
            n_vertices=len(c.relevance),
            relevance=_b64(c.relevance, "<f2"),
            colors=_b64(c.colors, "u1"),
        )
        for c in found.chunks
    ]
    return LiveHeatPublic(**fields, seq=found.seq, chunks=chunks)


_WHERE = ("centroid", "bbox_min", "bbox_max", "box")
TopK = Annotated[int, Query(ge=1, le=1000, description="Objects to return.")]


@router.get("/search", summary="Live session: search what is fused so far")
def live_search(space: str, text: Text, ctx: Ctx, top_k: TopK = 10) -> LiveSearchPublic:
    """Objects ranked for a text on the scene fused so far, scored as a version's search
    is (`.../versions/{v}/search`), with each object's place; the heat map on the live
    mesh is at `.../live/search/heat`."""
    return _live_search(space, text, ctx, top_k, heat=False)


@router.get("/search/heat", summary="Live session: search, with the heat map per mesh chunk")
def live_search_heat(space: str, text: Text, ctx: Ctx, top_k: TopK = 10) -> LiveHeatPublic:
    """What `.../live/search` answers, plus the relevance and heat colours of every vertex
    of every chunk of the live mesh (`.../live/mesh`) as of `seq`: each chunk's values are
    for its `revision` (its vertex order). Relevance is standardised over the whole scene,
    so a new frame can change it anywhere: search again when the mesh's `seq` moves on."""
    return _live_search(space, text, ctx, top_k, heat=True)


@router.post("/close", summary="Live session: close into a version")
def live_close(space: str, ctx: Ctx) -> dict:
    """Fuses what is queued, then stores the live scene as the space's next version (as
    the device's `close` message does); a device still connected gets the `closed` message."""
    session = live_sessions(ctx).get(space)
    v = _finish(ctx, session)
    out = {"space": v.space, "version": v.name, "n_objects": v.n_objects}
    session.notify({"type": "closed", **out})  # a device still connected is told too
    return out


@router.delete("", status_code=status.HTTP_204_NO_CONTENT, summary="Live session: discard")
def live_discard(space: str, ctx: Ctx) -> Response:
    """Ends the session without a version; its frames are deleted."""
    registry = live_sessions(ctx)
    session = registry.get(space)
    registry.remove(session)
    session.discard()
    return Response(status_code=status.HTTP_204_NO_CONTENT)
