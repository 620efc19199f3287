"""The FastAPI application: :func:`create_app` builds it from :class:`ServerSettings`."""

from __future__ import annotations

import logging
import shutil
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse
from fastapi.routing import APIRoute

from insitu import __version__
from insitu.models.registry import has_text_side
from insitu.server.auth import require_token, resolve_token
from insitu.server.context import ServerContext
from insitu.server.docs import DOCS_HTML
from insitu.server.errors import install_error_handlers
from insitu.server.jobs import JobRunner
from insitu.server.routers import PUBLIC, ROUTERS, SOCKETS
from insitu.server.routers.live import recover_live, shutdown_live
from insitu.server.routers.viewer import router as viewer_router
from insitu.server.scenes import EncoderFactory, SceneCache
from insitu.server.settings import API_PREFIX, ServerSettings
from insitu.server.uploads import BodyLimit
from insitu.spaces import cached_encoder
from insitu.store import Store

log = logging.getLogger("insitu.server")
WARM_THREAD = "insitu-warm-search"
"""The thread that loads the default search encoder when the server starts."""

DESCRIPTION = """\
The virtual twins of spaces: upload RGB-D captures, follow their processing, fetch meshes,
search in natural language, and teach objects.

Auth: every route but /health needs the header `Authorization: Bearer <token>`. The token
is generated on the first start, printed once and kept in DATA/.server/token (mode 0600), or
set with INSITU_TOKEN.

Errors: a JSON body {"error": kind, "detail": what was wrong}, with 401 (token), 404 (no
such space / version / object / job), 409 (clashes with the current state), 413 (too
large), 415 (not an archive), 422 (invalid input: names, options, archives, captures),
503 (a model's weights are missing, or the server is shutting down).

Binary responses: meshes are GLB (model/gltf-binary, default) or binary PLY; the search
relevance is a little-endian float16 array of one value per mesh vertex
(application/octet-stream, header X-Vertex-Count). Versions are vNNN, a number, or latest.
"""


def _warm_search(factory: EncoderFactory, spec: str) -> None:
    """Load the searching encoder of ``spec``; a failure is the first search's to report."""
    try:
        factory(spec)
    except Exception as exc:  # a background warm-up: the search that needs it says why
        log.debug("search encoder %r not loaded at start: %s", spec, exc)


def _clean_uploads(ctx: ServerContext) -> None:
    """Remove upload folders that no unfinished job needs (left by a crash)."""
    if not ctx.uploads.is_dir():
        return
    live = {j.params.get("upload") for j in ctx.store.list_jobs() if not j.finished}
    for folder in ctx.uploads.iterdir():
        if folder.name not in live:
            shutil.rmtree(folder, ignore_errors=True)


def create_app(
    settings: ServerSettings | None = None, *, encoder_factory: EncoderFactory | None = None
) -> FastAPI:
    """The insitu HTTP API.

    Args:
        settings: default: from the environment (``INSITU_*``).
        encoder_factory: ``factory(spec) -> Encoder`` for processing (``settings.encoder``)
            and search (the encoder a version was made with); default: the encoder registry,
            one loaded model per spec. Tests pass a small deterministic encoder here.

    The store is opened (and recovered) when the app starts (its lifespan), and closed, with
    the job pool, when it stops.
    """
    settings = settings or ServerSettings()
    factory = encoder_factory or (lambda spec: cached_encoder(spec, settings.device))

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = Store(settings.data_dir)
        try:
            token, generated = resolve_token(settings)
            if generated:
                log.warning(
                    "generated the API token (shown once; kept in %s, mode 0600):\n\n    %s\n",
                    settings.token_path,
                    token,
                )
            jobs = JobRunner(store, workers=settings.workers)
            scenes = SceneCache(store, factory, size=settings.scene_cache)
            ctx = ServerContext(settings, store, token, jobs, scenes, factory)
            if settings.backend == "ray":
                from insitu.execution import make_backend

                ctx.fuse_backend = make_backend(
                    "ray", address=settings.ray_address, workers=settings.ray_workers
                )
            app.state.ctx = ctx
            if encoder_factory is None and has_text_side(settings.encoder):
                # The default encoder's text side (the bridge's tokenizer: 35 ms) loads in the
                # background now, not in the first search of the server's life; an encoder
                # without one (OpenCLIP: its whole model) loads when a search needs it.
                threading.Thread(
                    target=_warm_search,
                    args=(factory, settings.encoder),
                    name=WARM_THREAD,
                    daemon=True,
                ).start()
            _clean_uploads(ctx)
            recover_live(ctx)
            if settings.demo:
                from insitu.server.demo import ensure_demo

                ensure_demo(ctx)
            try:
                yield
            finally:
                shutdown_live(ctx)
                jobs.shutdown()
                scenes.evict_all()
                if ctx.fuse_backend is not None:
                    ctx.fuse_backend.close()
        finally:
            store.close()

    app = FastAPI(
        title="insitu",
        version=__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        generate_unique_id_function=operation_id,
    )
    install_error_handlers(app)
    app.add_middleware(
        BodyLimit, max_body=settings.max_body_bytes, max_upload=settings.max_upload_bytes
    )
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
            expose_headers=["Location", "X-Vertex-Count", "X-Missing-Keys", "Content-Disposition"],
        )
    for router in PUBLIC:
        app.include_router(router, prefix=API_PREFIX)
    secured = [Depends(require_token)]
    for router in ROUTERS:
        app.include_router(router, prefix=API_PREFIX, dependencies=secured)
    for router in SOCKETS:
        app.include_router(router, prefix=API_PREFIX)
    app.include_router(viewer_router)  # before the meta router: "/" is the viewer
    app.include_router(_meta_router(app), prefix=API_PREFIX)
    return app


def operation_id(route: APIRoute) -> str:
    """An operation's id in the schema: its function's name (``list_spaces``, ``search``,
    ``upload_capture``, ...), short and stable, so generated clients get readable names."""
    return route.name


def _meta_router(app: FastAPI) -> APIRouter:
    meta = APIRouter(include_in_schema=False)

    @meta.get("/openapi.json", dependencies=[Depends(require_token)])
    def openapi() -> JSONResponse:
        return JSONResponse(app.openapi())

    @meta.get("/docs", response_class=HTMLResponse)
    def docs() -> HTMLResponse:
        return HTMLResponse(DOCS_HTML)

    @meta.get("/")
    def root(request: Request) -> RedirectResponse:
        return RedirectResponse(f"{API_PREFIX}/docs")

    return meta
