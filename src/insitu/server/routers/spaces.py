"""``/spaces``: create, list, get, delete."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from insitu.errors import Conflict
from insitu.server.context import Ctx, StoreDep
from insitu.server.schemas import SpaceCreate, SpacePublic, SpacesPublic
from insitu.server.settings import API_PREFIX
from insitu.store import Space

router = APIRouter(prefix="/spaces", tags=["spaces"])


def space_public(space: Space) -> SpacePublic:
    return SpacePublic(
        name=space.name,
        description=space.description,
        created=space.created,
        n_versions=space.n_versions,
    )


@router.post("", status_code=status.HTTP_201_CREATED, summary="Create a space")
def create_space(body: SpaceCreate, ctx: Ctx, response: Response) -> SpacePublic:
    with ctx.locks.write(body.name):
        space = ctx.store.create_space(body.name, description=body.description)
    response.headers["Location"] = f"{API_PREFIX}/spaces/{space.name}"
    return space_public(space)


@router.get("", summary="List spaces")
def list_spaces(store: StoreDep) -> SpacesPublic:
    spaces = [space_public(s) for s in store.list_spaces()]
    return SpacesPublic(data=spaces, count=len(spaces))


@router.get("/{space}", summary="Get a space")
def get_space(space: str, store: StoreDep) -> SpacePublic:
    return space_public(store.get_space(space))


@router.delete("/{space}", status_code=status.HTTP_204_NO_CONTENT, summary="Delete a space")
def delete_space(space: str, ctx: Ctx) -> Response:
    """Deletes the space with all its versions, objects, labels and jobs. Refused (409) while
    one of its jobs is queued or running: cancel it first."""
    name = ctx.store.get_space(space).name
    with ctx.locks.write(name):
        busy = [j.id for j in ctx.store.list_jobs(name) if not j.finished]
        if busy:
            raise Conflict(
                f"space {name!r} has unfinished jobs ({', '.join(busy)}); cancel them first"
            )
        ctx.store.delete_space(name)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
