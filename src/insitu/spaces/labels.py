"""The user's actions on objects (labels in the store) and the objects as the user sees them:
one implementation for the CLI, the server and the Python API.

Each action is ONE :meth:`Store.add_label` (one SQLite transaction), so a crash never leaves
half an action; the objects a client sees are the version's records as captured with the
active labels replayed in order, so :meth:`Store.undo_label` undoes exactly one action.

Label payloads (``Label.action``: payload), the format :mod:`insitu.learn.actions` replays
on a scene for in-situ learning (same meaning here, computed from the records alone):

- ``rename``: ``{"key": K, "name": N}`` (a personal name; also remembers the object);
- ``remember``: ``{"key": K, "label": L | None}`` or ``{"keys": [K, ...]}`` (track it
  across versions; ``label`` is its identity in the in-situ model, default the key);
- ``forget``: ``{"key": K}`` (stop tracking it; the name stays);
- ``merge``: ``{"keys": [K0, K1, ...], "name": N | None}`` (K1... become part of K0, which
  is remembered; stuff such as walls cannot be merged).

Replay skips a label that no longer applies (its object was merged away by an earlier
label), so undoing an early action never breaks the later ones.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from insitu.errors import ConfigError, Conflict, NotFound
from insitu.learn.actions import check_action
from insitu.scene.geometry import box_corners, upright_box
from insitu.store import Label, Store

ACTIONS = ("rename", "remember", "forget", "merge")


def _fresh(record: dict[str, Any]) -> dict[str, Any]:
    return {**record, "remembered": False, "merged_into": None, "members": [record["key"]]}


def _absorb(target: dict[str, Any], part: dict[str, Any]) -> None:
    n0, n1 = target["n_voxels"], part["n_voxels"]
    w = np.array([n0, n1], dtype=np.float64) / max(n0 + n1, 1)
    for field in ("centroid", "mean_color"):
        if field in target and field in part:
            mixed = w[0] * np.asarray(target[field]) + w[1] * np.asarray(part[field])
            target[field] = [round(float(v), 5) for v in mixed]
    if "score" in target and "score" in part:
        target["score"] = round(float(w[0] * target["score"] + w[1] * part["score"]), 5)
    lo = np.minimum(target["bbox_min"], part["bbox_min"])
    hi = np.maximum(target["bbox_max"], part["bbox_max"])
    target["bbox_min"] = [round(float(v), 5) for v in lo]
    target["bbox_max"] = [round(float(v), 5) for v in hi]
    target["size_m"] = [round(float(v), 5) for v in hi - lo]
    if isinstance(target.get("box"), dict) and isinstance(part.get("box"), dict):
        corners = np.concatenate([box_corners(target["box"]), box_corners(part["box"])])
        target["box"] = upright_box(corners, np.asarray(target["box"]["axes"][2]))
    target["n_voxels"] = n0 + n1
    target["members"] = [*target["members"], *part["members"]]


def apply_labels(records: Iterable[dict[str, Any]], labels: Iterable[Label]) -> dict[str, dict]:
    """The objects after the user's actions, by key (insertion order = stored order).

    Every record gets ``remembered`` (bool), ``merged_into`` (the key of the object it is now
    part of, or ``None``) and ``members`` (the keys it is made of, itself first).
    """
    objects = {r["key"]: _fresh(r) for r in records}
    for label in labels:
        if label.undone is not None:
            continue
        p = label.payload
        if label.action == "merge":
            keys = [k for k in p.get("keys", ()) if _live(objects, k)]
            if len(keys) < 2:
                continue
            target = objects[keys[0]]
            for key in keys[1:]:
                part = objects[key]
                _absorb(target, part)
                for member in part["members"]:
                    objects[member]["merged_into"] = keys[0]
                part["members"] = [key]
            target["remembered"] = True
            if p.get("name"):
                target["name"] = p["name"]
        elif label.action in ("rename", "remember", "forget"):
            keys = p.get("keys") if label.action == "remember" and "keys" in p else [p.get("key")]
            for key in keys if isinstance(keys, list) else ():
                if not _live(objects, key):
                    continue
                obj = objects[key]
                if p.get("carried_from"):
                    obj["carried_from"] = p["carried_from"]
                if label.action == "rename":
                    obj["name"] = p.get("name") or None
                    obj["remembered"] = True
                elif label.action == "remember":
                    obj["remembered"] = True
                else:
                    obj["remembered"] = False
    return objects


def _live(objects: dict[str, dict], key: object) -> bool:
    return isinstance(key, str) and key in objects and objects[key]["merged_into"] is None


def current_objects(store: Store, space: str, version: str) -> dict[str, dict]:
    """The objects of a version as the user sees them now."""
    return apply_labels(store.list_objects(space, version), store.list_labels(space, version))


def current_objects_kept(store: Store, space: str, version: str) -> Mapping[str, dict]:
    """:func:`current_objects`, kept per store and version while nothing in the store
    changes (:meth:`Store.revision`), for readers that do not modify them (a search applies
    names and merges to each result: reading and replaying the records was 1.7 ms of every
    search of a 57-object version)."""
    revision = store.revision()  # before the records it vouches for
    with _KEPT_LOCK:
        hit = _KEPT.get(store, {}).get((space, version))
    if hit is not None and hit[0] == revision:
        return hit[1]
    objects = current_objects(store, space, version)
    with _KEPT_LOCK:
        kept = _KEPT.setdefault(store, {})
        if len(kept) >= _KEPT_VERSIONS:
            kept.clear()
        kept[(space, version)] = (revision, objects)
    return objects


_KEPT: weakref.WeakKeyDictionary[Store, dict[tuple[str, str], tuple[int, dict]]] = (
    weakref.WeakKeyDictionary()
)
_KEPT_VERSIONS = 16
_KEPT_LOCK = threading.Lock()


def check_live(
    store: Store, space: str, version: str, objects: dict[str, dict], keys: Iterable[str]
) -> None:
    """Every key is an object of this version that was not merged into another.

    Raises:
        NotFound: unknown key (the message says if another version has it).
        Conflict: the object is part of another now, or belongs to a different version.
    """
    for key in keys:
        if key not in objects:
            others = [
                v.name
                for v in store.list_versions(space)
                if v.name != version
                and any(o["key"] == key for o in store.list_objects(space, v.name))
            ]
            if others:
                raise Conflict(
                    f"object {key!r} is not in {space}/{version} (it is an object of "
                    f"{', '.join(others)}); an action applies to objects of one version"
                )
            known = ", ".join(list(objects)[:12]) + (" ..." if len(objects) > 12 else "")
            raise NotFound(f"{space}/{version} has no object {key!r} (objects: {known or 'none'})")
        into = objects[key]["merged_into"]
        if into is not None:
            raise Conflict(f"object {key!r} was merged into {into!r}; act on {into!r} instead")


def merged_ids(objects: dict[str, dict]) -> dict[int, int]:
    """object id -> object id of the object it was merged into (for colours and meshes)."""
    out = {}
    for obj in objects.values():
        into = obj["merged_into"]
        if into is not None and "object_id" in obj and "object_id" in objects[into]:
            out[int(obj["object_id"])] = int(objects[into]["object_id"])
    return out


def act(store: Store, space: str, version: str, action: str, payload: dict[str, Any]) -> Label:
    """Log one user action on a version's objects, after checking it against the objects as
    they are now; returns its label. The caller serialises writes to a space (the server
    holds the space's write lock).

    ``payload``: ``rename`` ``{"key", "name"}``; ``remember`` ``{"key", "label"?}`` or
    ``{"keys"}``; ``forget`` ``{"key"}``; ``merge`` ``{"keys", "name"?}``.

    Raises:
        ConfigError: unknown action or malformed payload; a key given twice; stuff merged.
        NotFound: unknown version or key.
        Conflict: a key was merged into another; remember of a remembered object (without
            a new label), forget of one not remembered.
    """
    keys = payload.get("keys")
    if isinstance(keys, list) and len(set(map(str, keys))) != len(keys):
        raise ConfigError(f"{action}: a key is given twice in {keys}")
    check_action({"action": action, **payload})
    keys = list(payload["keys"]) if "keys" in payload else [payload["key"]]
    objects = current_objects(store, space, version)
    check_live(store, space, version, objects, keys)
    if action == "merge":
        stuff = [k for k in keys if objects[k].get("stuff")]
        if stuff:
            raise ConfigError(f"merge: walls, floor and other stuff cannot be merged: {stuff}")
    elif action == "remember" and payload.get("label") is None:
        done = [k for k in keys if objects[k]["remembered"]]
        if done:
            raise Conflict(f"object {done[0]!r} is already remembered")
    elif action == "forget" and not objects[keys[0]]["remembered"]:
        raise Conflict(f"object {keys[0]!r} is not remembered")
    return store.add_label(space, version, action, payload)


def undo(store: Store, space: str, version: str | None, label_id: int | None = None) -> Label:
    """Undo one action: ``label_id`` (of ``version``, or of any version when ``version`` is
    None), or the version's last active action.

    Raises:
        NotFound: the version has no such action, or no action left to undo.
        Conflict: it is already undone.
    """
    if version is None:
        if label_id is None:
            raise ConfigError("undo: give the label id or the version whose last action to undo")
        return store.undo_label(space, label_id)
    labels = store.list_labels(space, version, include_undone=True)
    if label_id is None:
        active = [lab for lab in labels if lab.active]
        if not active:
            raise NotFound(f"{space}/{version} has no action to undo")
        label_id = active[-1].id
    elif label_id not in {lab.id for lab in labels}:
        raise NotFound(f"{space}/{version} has no action {label_id}")
    return store.undo_label(space, label_id)


def acted_on(objects: dict[str, dict], label: Label) -> dict | None:
    """The object an action was about (the merge's kept object), as it is now."""
    keys = label.payload.get("keys") or [label.payload.get("key")]
    key = keys[0] if keys and isinstance(keys[0], str) else None
    return objects.get(key) if key is not None else None
