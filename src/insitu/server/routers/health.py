"""``/health`` (no auth: for load balancers and scripts) and ``/version``."""

from __future__ import annotations

import platform

import torch
from fastapi import APIRouter

from insitu import __version__
from insitu.server.context import Ctx
from insitu.server.schemas import HealthPublic, InfoPublic

API_VERSION = "1"

router = APIRouter(tags=["service"])
info_router = APIRouter(tags=["service"])


@router.get("/health", summary="Liveness (no auth)")
def health() -> HealthPublic:
    return HealthPublic(status="ok")


@info_router.get("/version", summary="Software versions and processing setup")
def server_version(ctx: Ctx) -> InfoPublic:
    device = ctx.settings.device or ("cuda" if torch.cuda.is_available() else "cpu")
    return InfoPublic(
        insitu=__version__,
        api=API_VERSION,
        python=platform.python_version(),
        torch=torch.__version__,
        encoder=ctx.settings.encoder,
        device=device,
        jobs_running=ctx.jobs.active(),
    )
