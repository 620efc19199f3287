"""Natural-language search of a version: ranked objects, per-vertex relevance (float16), or
the heat-map mesh."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Request, Response

from insitu.query import QueryConfig, QueryResult
from insitu.scene.export import scene_mesh
from insitu.server.context import Ctx, ServerContext
from insitu.server.routers.meshes import MESH_RESPONSES, Format, mesh_response
from insitu.server.schemas import BINARY, RankedObjectPublic, SearchPublic
from insitu.spaces.named_search import ALL_OBJECTS
from insitu.spaces.named_search import search as spaces_search
from insitu.store import Version

router = APIRouter(prefix="/spaces/{space}/versions/{version}/search", tags=["search"])

Text = Annotated[
    str, Query(min_length=1, max_length=500, description="What to look for, in words.")
]
TopK = Annotated[int, Query(ge=1, le=1000, description="Objects to return.")]

RELEVANCE_DOC = (
    "The relevance of every mesh vertex to the text, in [0, 1], in the mesh's vertex order: "
    "a little-endian float16 array of V values (2 V bytes; numpy: "
    "`np.frombuffer(body, '<f2')`, JS: `new Float16Array(buf)` or decode the halves). "
    "Header `X-Vertex-Count` gives V."
)


def run_search(
    ctx: ServerContext, space: str, version: str, text: str, top_k: int = ALL_OBJECTS
) -> tuple[Version, QueryResult]:
    """:func:`insitu.spaces.search` on the version's searcher of the scene cache."""
    v = ctx.version(space, version)
    _, _, result = spaces_search(
        ctx.store,
        v.space,
        text,
        version=v.name,
        config=QueryConfig(top_k=top_k),
        searcher=ctx.scenes.search(v),
    )
    return v, result


@router.get("", summary="Search: ranked objects for a text")
def search(space: str, version: str, text: Text, ctx: Ctx, top_k: TopK = 10) -> SearchPublic:
    """Ranked objects (walls, floor and other stuff left out). The per-vertex relevance is at
    `.../search/relevance`, the heat-map mesh at `.../search/mesh`."""
    v, result = run_search(ctx, space, version, text, top_k)
    low, high = result.heat_range()
    return SearchPublic(
        space=v.space,
        version=v.name,
        text=result.text,
        negatives=result.negatives,
        objects=[RankedObjectPublic(**o.to_dict()) for o in result.objects],
        vertex_count=len(result.relevance),
        heat_low=low,
        heat_high=high,
    )


@router.get(
    "/relevance",
    summary="Search: relevance per vertex (float16)",
    description=RELEVANCE_DOC,
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": BINARY}, "description": RELEVANCE_DOC}
    },
)
def search_relevance(space: str, version: str, text: Text, ctx: Ctx) -> Response:
    _, result = run_search(ctx, space, version, text)
    data = np.asarray(result.relevance, dtype="<f2").tobytes()
    headers = {"X-Vertex-Count": str(len(result.relevance))}
    return Response(data, media_type="application/octet-stream", headers=headers)


@router.get(
    "/mesh",
    summary="Search: the heat-map mesh",
    response_class=Response,
    responses=MESH_RESPONSES,
)
def search_mesh(
    space: str, version: str, text: Text, ctx: Ctx, request: Request, format: Format = "glb"
) -> Response:
    """The version's mesh coloured by relevance: grey below the search's `heat_low`, turbo
    from `heat_low` to `heat_high` over it; per-vertex `_relevance` (GLB) / `relevance` (PLY)
    attribute; the same as `.../mesh?color=heat&text=...`."""
    v, result = run_search(ctx, space, version, text)
    scene = ctx.scenes.scene(v)
    colors = result.heat_colors(np.asarray(scene.mesh.colors))
    mesh = scene_mesh(scene, relevance=result.relevance)
    name, accept = f"{v.space}-{v.name}-heat", request.headers.get("accept")
    return mesh_response(mesh, format, name, colors, up=scene.up, accept=accept)
