"""``/spaces/{space}/versions/{version}/objects``: list with filters, get, and the user's
actions (rename, remember, forget, merge, undo), each stored as one label."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query

from insitu.errors import ConfigError
from insitu.server.context import Ctx, ServerContext, StoreDep
from insitu.server.schemas import (
    ActionPublic,
    LabelPublic,
    LabelsPublic,
    MergeCreate,
    ObjectPublic,
    ObjectsPublic,
    RememberCreate,
    RenameCreate,
    UndoCreate,
)
from insitu.spaces.labels import act, acted_on, check_live, current_objects, undo
from insitu.store import Label

router = APIRouter(prefix="/spaces/{space}/versions/{version}", tags=["objects"])


def object_public(record: dict[str, Any]) -> ObjectPublic:
    return ObjectPublic(**record)


def label_public(label: Label) -> LabelPublic:
    return LabelPublic(**label.to_dict())


@router.get("/objects", summary="List objects (after the user's actions)")
def list_objects(
    space: str,
    version: str,
    ctx: Ctx,
    class_name: Annotated[str | None, Query(description="Only this class.")] = None,
    name: Annotated[str | None, Query(description="Only objects the user named so.")] = None,
    stuff: Annotated[bool | None, Query(description="Only (or no) walls, floor, ...")] = None,
    remembered: Annotated[bool | None, Query(description="Only (or no) remembered ones.")] = None,
    min_voxels: Annotated[int, Query(ge=0)] = 0,
    include_merged: Annotated[
        bool, Query(description="Also list objects merged into others.")
    ] = False,
) -> ObjectsPublic:
    v = ctx.version(space, version)
    objects = [
        o
        for o in current_objects(ctx.store, v.space, v.name).values()
        if (class_name is None or o["class_name"] == class_name)
        and (name is None or o.get("name") == name)
        and (stuff is None or bool(o.get("stuff")) == stuff)
        and (remembered is None or o["remembered"] == remembered)
        and o["n_voxels"] >= min_voxels
        and (include_merged or o["merged_into"] is None)
    ]
    return ObjectsPublic(data=[object_public(o) for o in objects], count=len(objects))


@router.get("/objects/{key}", summary="Get one object")
def get_object(space: str, version: str, key: str, ctx: Ctx) -> ObjectPublic:
    v = ctx.version(space, version)
    objects = current_objects(ctx.store, v.space, v.name)
    if key not in objects:
        check_live(ctx.store, v.space, v.name, objects, [key])  # raises with a good message
    return object_public(objects[key])


def _act(
    ctx: ServerContext, space: str, version: str, action: str, payload: dict[str, Any]
) -> ActionPublic:
    v = ctx.version(space, version)
    with ctx.locks.write(v.space):
        label = act(ctx.store, v.space, v.name, action, payload)
        obj = acted_on(current_objects(ctx.store, v.space, v.name), label)
    return ActionPublic(label=label_public(label), object=object_public(obj) if obj else None)


@router.post("/objects/{key}/rename", summary="Give an object a personal name")
def rename_object(space: str, version: str, key: str, body: RenameCreate, ctx: Ctx) -> ActionPublic:
    """The name also remembers the object (it is then tracked across versions); search
    finds it by its name."""
    return _act(ctx, space, version, "rename", {"key": key, "name": body.name})


@router.post("/objects/{key}/remember", summary="Remember an object (track it across versions)")
def remember_object(
    space: str, version: str, key: str, ctx: Ctx, body: RememberCreate | None = None
) -> ActionPublic:
    label = body.label if body else None
    return _act(ctx, space, version, "remember", {"key": key, "label": label})


@router.post("/objects/{key}/forget", summary="Forget a remembered object")
def forget_object(space: str, version: str, key: str, ctx: Ctx) -> ActionPublic:
    return _act(ctx, space, version, "forget", {"key": key})


@router.post("/objects/merge", summary="Merge objects into the first one")
def merge_objects(space: str, version: str, body: MergeCreate, ctx: Ctx) -> ActionPublic:
    """All keys must be live objects of this version (not already merged away); the first
    keeps its key and gets the others as members."""
    return _act(ctx, space, version, "merge", {"keys": body.keys, "name": body.name})


@router.post("/objects/undo", summary="Undo an action on this version, by its label id")
def undo_action(space: str, version: str, ctx: Ctx, body: UndoCreate | None = None) -> ActionPublic:
    """``label_id`` is the id in the action's response (``label.id``). 404: this version has
    no such action; 409: it is already undone; 422: no ``label_id`` (there is no "undo the
    last action": it could be another client's)."""
    if body is None:
        raise ConfigError(
            'undo needs the body {"label_id": N}: the id of the action to undo, from its '
            "response (label.id)"
        )
    v = ctx.version(space, version)
    with ctx.locks.write(v.space):
        label = undo(ctx.store, v.space, v.name, body.label_id)
        obj = acted_on(current_objects(ctx.store, v.space, v.name), label)
    return ActionPublic(label=label_public(label), object=object_public(obj) if obj else None)


@router.get("/labels", summary="The user's actions on this version, oldest first")
def list_labels(
    space: str,
    version: str,
    store: StoreDep,
    include_undone: Annotated[bool, Query()] = False,
) -> LabelsPublic:
    labels = [
        label_public(lab)
        for lab in store.list_labels(space, version, include_undone=include_undone)
    ]
    return LabelsPublic(data=labels, count=len(labels))
