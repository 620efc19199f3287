"""Differences between two versions (unchanged / moved / missing / new) and the last geometry
of the objects missing from a version."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response

from insitu.server.context import Ctx
from insitu.server.errors import NotImplementedYet
from insitu.server.routers.meshes import Format
from insitu.server.schemas import DiffPublic

router = APIRouter(prefix="/spaces/{space}", tags=["diff"])

_MISSING = (
    "version diff is not available in this build yet (insitu.learn has no re-identification "
    "/ diff entry point the server can call)"
)


@router.get("/diff", summary="What changed between two versions")
def diff_versions(
    space: str,
    ctx: Ctx,
    base: Annotated[str, Query(description="The earlier version (vNNN).")],
    version: Annotated[str, Query(description="The later version (vNNN or latest).")] = "latest",
) -> DiffPublic:
    ctx.store.get_version(space, base)
    ctx.store.get_version(space, version)
    raise NotImplementedYet(_MISSING)


@router.get(
    "/versions/{version}/missing/mesh",
    summary="Last geometry of the remembered objects missing from a version",
    response_class=Response,
)
def missing_mesh(space: str, version: str, ctx: Ctx, format: Format = "glb") -> Response:
    ctx.store.get_version(space, version)
    raise NotImplementedYet(_MISSING)
