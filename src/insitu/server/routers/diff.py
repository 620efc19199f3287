"""Differences between two versions (unchanged / moved / missing / new) and the last geometry
of the objects missing from a version."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request, Response

from insitu.server.context import Ctx
from insitu.server.routers.meshes import MESH_RESPONSES, Format, mesh_response
from insitu.server.schemas import CarryOverPublic, DiffPublic, LabelPublic
from insitu.spaces.learning import carry_over as carry
from insitu.spaces.learning import missing_mesh as missing_objects_mesh
from insitu.spaces.learning import previous_version

router = APIRouter(prefix="/spaces/{space}", tags=["diff"])

Base = Annotated[str, Query(description="The earlier version (vNNN).")]
Later = Annotated[str, Query(description="The later version (vNNN or latest).")]


@router.get("/diff", summary="What changed between two versions")
def diff_versions(
    space: str,
    ctx: Ctx,
    base: Base,
    version: Later = "latest",
) -> DiffPublic:
    """For every object remembered on ``base`` (with the user's merges): found in
    ``version`` unchanged or moved (with its motion), or missing; and the objects the
    space's in-situ model does not know (``new``). 404: unknown version; 409: no model yet
    (POST /learn first); 422: base and version are the same."""
    return DiffPublic(**ctx.diff(space, base, version).to_dict())


@router.post("/diff/carry-over", summary="Keep what was taught on base for the objects found")
def carry_over(
    space: str,
    ctx: Ctx,
    base: Base,
    version: Later = "latest",
) -> CarryOverPublic:
    """For every object remembered on ``base`` that the diff finds in ``version``: log on
    ``version`` its merge with its fragments, remember it under its label and give it its
    personal name (each label's payload says ``carried_from``). Objects already taught on
    ``version`` keep what the user did there; a second call adds nothing. 404: unknown
    version; 409: no model yet; 422: base and version are the same."""
    run = ctx.diff(space, base, version)
    with ctx.locks.write(run.base.space):
        added = carry(ctx.store, run, scene_of=ctx.scenes.scene)
    return CarryOverPublic(
        space=run.base.space,
        base=run.base.name,
        version=run.version.name,
        added=[LabelPublic(**lab.to_dict()) for lab in added],
    )


@router.get(
    "/versions/{version}/missing/mesh",
    summary="Last geometry of the remembered objects missing from a version",
    response_class=Response,
    responses=MESH_RESPONSES,
)
def missing_mesh(
    space: str,
    version: str,
    ctx: Ctx,
    request: Request,
    format: Format = "glb",
    base: Annotated[
        str | None, Query(description="The earlier version (default: the one before).")
    ] = None,
) -> Response:
    """The objects remembered on ``base`` that the diff finds missing from ``version``, as
    they were last seen (the base's mesh), placed in ``version``'s frame and drawn red;
    header X-Missing-Keys lists them. 404: none is missing; 409: no model yet, or no
    earlier version."""
    v = ctx.version(space, version)
    b = ctx.version(v.space, base) if base is not None else previous_version(ctx.store, v)
    run = ctx.diff(v.space, b.name, v.name)
    mesh, keys = missing_objects_mesh(run)
    name = f"{v.space}-{v.name}-missing-from-{b.name}"
    up, accept = ctx.scenes.scene(v).up, request.headers.get("accept")
    response = mesh_response(mesh, format, name, up=up, accept=accept)
    response.headers["X-Missing-Keys"] = ",".join(keys)
    return response
