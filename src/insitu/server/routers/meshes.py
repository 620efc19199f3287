"""Meshes of a version (GLB by default, or PLY), coloured by rgb / class / object / heat map,
and the meshes of single objects."""

from __future__ import annotations

import re
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import FileResponse

from insitu.errors import ConfigError, NotFound
from insitu.scene.colors import vertex_colors
from insitu.scene.export import faces_of, scene_mesh
from insitu.scene.mesh import Mesh
from insitu.server.context import Ctx, ServerContext
from insitu.server.scenes import MEDIA, encode_mesh
from insitu.server.schemas import BINARY
from insitu.spaces.labels import check_live, current_objects, merged_ids
from insitu.store import Version

OCTET = "application/octet-stream"

router = APIRouter(prefix="/spaces/{space}/versions/{version}", tags=["meshes"])

Format = Annotated[Literal["glb", "ply"], Query(description="glb (default) or binary ply.")]
Coloring = Annotated[
    Literal["rgb", "class", "object", "heat"],
    Query(description="Vertex colours: fused rgb, class, object, or the heat map of `text`."),
]
Text = Annotated[str | None, Query(min_length=1, max_length=500, description="For color=heat.")]

MESH_RESPONSES = {
    200: {
        "content": {MEDIA["glb"]: BINARY, MEDIA["ply"]: BINARY, OCTET: BINARY},
        "description": "The mesh (GLB or PLY by `format`); header X-Vertex-Count gives its "
        "number of vertices. Sent as model/gltf-binary or application/x-ply, or as "
        "application/octet-stream to a client that asks only for that (Accept).",
    }
}


def media_type(fmt: str, accept: str | None) -> str:
    """The content type for a mesh of ``fmt``: its own, or application/octet-stream when the
    client's ``Accept`` header names that and not the mesh's own type (generic clients)."""
    wanted = {p.split(";")[0].strip().lower() for p in (accept or "").split(",")}
    return OCTET if OCTET in wanted and MEDIA[fmt] not in wanted else MEDIA[fmt]


def mesh_response(
    mesh: Mesh,
    fmt: str,
    filename: str,
    colors: np.ndarray | None = None,
    *,
    up: np.ndarray | None = None,
    accept: str | None = None,
) -> Response:
    """``mesh`` encoded as ``fmt`` (with ``colors`` per vertex, if given; gravity-aligned on
    ``up``), served inline as ``filename.fmt`` with its vertex count in ``X-Vertex-Count``
    (as the type :func:`media_type` picks for the request's ``accept`` header)."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", filename)
    headers = {
        "Content-Disposition": f'inline; filename="{safe}.{fmt}"',
        "X-Vertex-Count": str(mesh.n_vertices),
    }
    data = encode_mesh(mesh, fmt, colors, up=up)
    return Response(data, media_type=media_type(fmt, accept), headers=headers)


def colored_mesh(ctx: ServerContext, v: Version, coloring: str, text: str | None) -> Mesh:
    """A version's mesh with its per-vertex attributes (and the relevance, for the heat
    map) and ``coloring``'s colours."""
    scene = ctx.scenes.scene(v)
    if coloring == "heat":
        if not text:
            raise ConfigError("color=heat needs the query text: add &text=...")
        result = ctx.scenes.search(v)(text)
        mesh = scene_mesh(scene, relevance=result.relevance)
        mesh.colors = result.heat_colors(np.asarray(scene.mesh.colors))
        return mesh
    merged = (
        merged_ids(current_objects(ctx.store, v.space, v.name)) if coloring == "object" else None
    )
    mesh = scene_mesh(scene)
    mesh.colors = vertex_colors(scene, coloring, merged=merged)
    return mesh


@router.get(
    "/mesh",
    summary="The version's mesh",
    response_class=Response,
    responses=MESH_RESPONSES,
)
def version_mesh(
    space: str,
    version: str,
    ctx: Ctx,
    request: Request,
    format: Format = "glb",
    color: Coloring = "rgb",
    text: Text = None,
) -> Response:
    v = ctx.version(space, version)
    scene = ctx.scenes.scene(v)
    n = scene.mesh.n_vertices
    name = f"{v.space}-{v.name}-{color}"
    stored = v.path / f"mesh.{format}"
    if color == "rgb" and stored.is_file():
        headers = {"X-Vertex-Count": str(n)}
        return FileResponse(
            stored,
            media_type=media_type(format, request.headers.get("accept")),
            filename=f"{name}.{format}",
            headers=headers,
            content_disposition_type="inline",
        )
    mesh = colored_mesh(ctx, v, color, text)
    return mesh_response(mesh, format, name, up=scene.up, accept=request.headers.get("accept"))


@router.get(
    "/objects/{key}/mesh",
    summary="One object's mesh (with its merged parts)",
    response_class=Response,
    responses=MESH_RESPONSES,
)
def object_mesh(
    space: str,
    version: str,
    key: str,
    ctx: Ctx,
    request: Request,
    format: Format = "glb",
    color: Coloring = "rgb",
    text: Text = None,
) -> Response:
    v = ctx.version(space, version)
    objects = current_objects(ctx.store, v.space, v.name)
    check_live(ctx.store, v.space, v.name, objects, [key])
    scene = ctx.scenes.scene(v)
    ids = [int(objects[m]["object_id"]) for m in objects[key]["members"]]
    mask = np.isin(np.asarray(scene.face_object), ids)
    mesh = faces_of(colored_mesh(ctx, v, color, text), mask)
    if mesh.n_faces == 0:
        raise NotFound(f"object {key!r} has no faces in the mesh (too small to mesh)")
    name = f"{v.space}-{v.name}-{key}"
    return mesh_response(mesh, format, name, up=scene.up, accept=request.headers.get("accept"))
