"""User actions on a version of a space: merge, rename, remember, forget; replay of the log.

Everything here is pure and in memory: a function takes a :class:`~insitu.scene.Scene` and
returns an updated copy (the input is never changed), and :func:`replay` rebuilds the
personalisation of a version from its action log. The store persists the log (one JSON
payload per action) and implements undo by marking an action undone and replaying; undone
actions are skipped here.

Actions (JSON dicts; extra fields are ignored):

- ``{"action": "merge", "keys": ["chair:1", "chair:4"], "name": "my chair"}``: the objects
  become one, which keeps the first key and class; the others' voxels, vertices and faces
  take its id. ``name`` is optional.
- ``{"action": "rename", "key": "bottle:2", "name": "Joe's thermos"}``: a personal name;
  the key stays. ``name`` ``None`` or ``""`` clears it.
- ``{"action": "remember", "key": "cup:0", "label": "..."}``: track the
  object as it is (``"keys"``, a list, remembers several). ``label`` is the identity in the
  in-situ model (default: the key); a later version passes the identity it was found as.
- ``{"action": "forget", "key": "cup:0"}``: stop tracking it (the name stays); its label's
  class is retired from the model. ``{"action": "forget", "label": "..."}`` retires a label
  learnt on an earlier version.

Merge and rename also remember the object (the paper: "objects that are merged, renamed, or
remembered are flagged as positive samples with a unique label"). Each tracked object is one
positive class of the in-situ model; everything else is the null class.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from insitu.errors import ConfigError
from insitu.scene.geometry import upright_box
from insitu.scene.scene import Scene, SceneObject

ACTIONS = ("merge", "rename", "remember", "forget")


@dataclass(frozen=True)
class Tracked:
    """One remembered object of a version.

    Attributes:
        key: the object's key in this version's scene.
        label: its identity in the in-situ model (stable across versions).
        name: personal name, if any.
    """

    key: str
    label: str
    name: str | None = None

    def to_dict(self) -> dict:
        return {"key": self.key, "label": self.label, "name": self.name}


@dataclass
class Personalization:
    """What the user taught on one version: tracked objects (in the order first tracked).

    Attributes:
        tracked: key -> :class:`Tracked`.
        names: key -> personal name, for every renamed object (tracked or not).
        merged: kept key -> the keys merged into it (after replay, those keys are gone).
        forgotten: labels the user forgot here (their classes are retired from the model).
    """

    tracked: dict[str, Tracked] = field(default_factory=dict)
    names: dict[str, str] = field(default_factory=dict)
    merged: dict[str, list[str]] = field(default_factory=dict)
    forgotten: set[str] = field(default_factory=set)

    @property
    def keys(self) -> list[str]:
        return list(self.tracked)

    @property
    def labels(self) -> list[str]:
        return [t.label for t in self.tracked.values()]

    def remember(self, key: str, *, label: str | None = None) -> None:
        """Track ``key`` (again); its label defaults to the key, or stays what it was."""
        prev = self.tracked.get(key)
        name = self.names.get(key)
        lab = label or (prev.label if prev else key)
        if any(t.label == lab and t.key != key for t in self.tracked.values()):
            raise ConfigError(f"label {lab!r} is already tracked as another object")
        self.tracked[key] = Tracked(key, lab, name)
        self.forgotten.discard(lab)

    def to_dict(self) -> dict:
        return {
            "tracked": [t.to_dict() for t in self.tracked.values()],
            "names": dict(self.names),
            "merged": {k: list(v) for k, v in self.merged.items()},
            "forgotten": sorted(self.forgotten),
        }

    @staticmethod
    def from_dict(d: Mapping) -> Personalization:
        p = Personalization(names=dict(d.get("names", {})))
        p.merged = {k: list(v) for k, v in d.get("merged", {}).items()}
        p.forgotten = set(d.get("forgotten", []))
        for t in d.get("tracked", []):
            p.tracked[t["key"]] = Tracked(t["key"], t["label"], t.get("name"))
        return p


def normalize_action(action: Any) -> dict | None:
    """One action as a flat dict, or ``None`` when it is undone.

    Accepts a flat dict (``{"action": ..., **payload}``), a dict with a ``"payload"`` (the
    store's label records, with ``"undone"``), or an object with ``action``, ``payload`` and
    ``active`` attributes (:class:`insitu.store.Label`).
    """
    if not isinstance(action, Mapping):
        if not hasattr(action, "action"):
            raise ConfigError(f"not an action: {action!r}")
        if not getattr(action, "active", True):
            return None
        return {"action": action.action, **dict(getattr(action, "payload", {}) or {})}
    if action.get("undone"):
        return None
    if "payload" in action and isinstance(action["payload"], Mapping):
        return {"action": action.get("action"), **action["payload"]}
    return dict(action)


def _keys_of(a: dict) -> list[str]:
    keys = a.get("keys", [a["key"]] if "key" in a else [])
    if isinstance(keys, str) or not keys or not all(isinstance(k, str) for k in keys):
        raise ConfigError(f"{a.get('action')}: needs 'key' or a list 'keys', got {a!r}")
    return list(keys)


def replay(scene: Scene, actions: Iterable[Any]) -> tuple[Scene, Personalization]:
    """Apply a version's action log, in order, to the scene as captured.

    Returns the updated scene (merges and names applied) and the personalisation.

    Raises:
        ConfigError: an unknown action or a malformed payload.
        NotFound: an action names a key the scene (at that point) does not have.
    """
    pers = Personalization()
    for raw in actions:
        a = normalize_action(raw)
        if a is None:
            continue
        kind = a.get("action")
        if kind not in ACTIONS:
            raise ConfigError(f"unknown action {kind!r} (expected one of {ACTIONS})")
        if kind == "merge":
            keys = _keys_of(a)
            scene = merge_objects(scene, keys, name=a.get("name"))
            _after_merge(pers, keys, a.get("name"))
        elif kind == "rename":
            key = _keys_of(a)[0]
            new_name = a.get("name") or None
            scene = rename(scene, key, new_name)
            if new_name:
                pers.names[key] = new_name
            else:
                pers.names.pop(key, None)
            pers.remember(key, label=a.get("label"))
            pers.tracked[key] = dataclasses.replace(pers.tracked[key], name=new_name)
        elif kind == "remember":
            for key in _keys_of(a):
                scene.object(key)  # NotFound for unknown keys
                pers.remember(key, label=a.get("label"))
        else:  # forget
            if "label" in a and "key" not in a and "keys" not in a:
                pers.forgotten.add(str(a["label"]))
                pers.tracked = {k: t for k, t in pers.tracked.items() if t.label != a["label"]}
                continue
            for key in _keys_of(a):
                scene.object(key)
                gone = pers.tracked.pop(key, None)
                if gone is not None:
                    pers.forgotten.add(gone.label)
    return scene, pers


def _after_merge(pers: Personalization, keys: list[str], name: str | None) -> None:
    """The merged object keeps the first tracked label among ``keys``; the labels of the
    other tracked objects are retired (their objects are now part of it)."""
    kept, gone = keys[0], keys[1:]
    labels = [pers.tracked[k].label for k in keys if k in pers.tracked]
    for k in gone:
        pers.tracked.pop(k, None)
        pers.names.pop(k, None)
        pers.merged.setdefault(kept, []).extend([k, *pers.merged.pop(k, [])])
    if name:
        pers.names[kept] = name
    pers.tracked.pop(kept, None)
    pers.remember(kept, label=labels[0] if labels else None)
    pers.forgotten.update(labels[1:])


def rename(scene: Scene, key: str, name: str | None) -> Scene:
    """A copy of ``scene`` in which object ``key`` has the personal name ``name``.

    Raises:
        NotFound: no object ``key``.
        ConfigError: ``name`` is not a string (or None).
    """
    if name is not None and not isinstance(name, str):
        raise ConfigError(f"rename: name must be a string, got {name!r}")
    scene.object(key)
    objects = [
        dataclasses.replace(o, name=(name or None)) if o.key == key else o for o in scene.objects
    ]
    return dataclasses.replace(scene, objects=objects, meta=dict(scene.meta))


def merge_objects(scene: Scene, keys: list[str], *, name: str | None = None) -> Scene:
    """A copy of ``scene`` in which the objects ``keys`` are one object.

    The merged object keeps the first key, class and (unless ``name`` is given) name; the
    voxels, vertices and faces of the others take its id. Object ids are renumbered 1..K in
    the original order (keys stay), so per-voxel, per-vertex and per-face id arrays are new.

    Raises:
        ConfigError: fewer than two distinct keys, or a stuff object (wall, floor, ...).
        NotFound: a key the scene does not have.
    """
    if isinstance(keys, str) or len(dict.fromkeys(keys)) < 2:
        raise ConfigError(f"merge: needs at least two distinct keys, got {keys!r}")
    keys = list(dict.fromkeys(keys))
    objs = [scene.object(k) for k in keys]
    if any(o.stuff for o in objs):
        raise ConfigError(f"merge: stuff objects (wall, floor, ...) cannot be merged: {keys}")
    kept = objs[0]
    gone = {o.object_id for o in objs[1:]}
    remap = np.zeros(len(scene.objects) + 1, dtype=np.int32)
    survivors: list[SceneObject] = []
    for o in scene.objects:
        if o.object_id in gone:
            continue
        survivors.append(o)
        remap[o.object_id] = len(survivors)
    for oid in gone:
        remap[oid] = remap[kept.object_id]
    max_id = len(scene.objects)

    def apply(ids: np.ndarray) -> np.ndarray:
        ids = np.asarray(ids)
        return remap[np.clip(ids, 0, max_id)].astype(np.int32)

    voxel_object = apply(scene.voxel_object)
    objects = []
    for o in survivors:
        new_id = int(remap[o.object_id])
        if o is kept:
            o = _merged_record(scene, voxel_object == new_id, kept, new_id, name)
        else:
            o = dataclasses.replace(o, object_id=new_id)
        objects.append(o)
    return dataclasses.replace(
        scene,
        voxel_object=voxel_object,
        vertex_object=apply(scene.vertex_object),
        face_object=apply(scene.face_object),
        objects=objects,
        meta=dict(scene.meta),
        object_sums=None,  # the sums of the objects before the merge
    )


def _merged_record(
    scene: Scene, members: np.ndarray, kept: SceneObject, oid: int, name: str | None
) -> SceneObject:
    """The record of ``kept`` after a merge: the voxels ``members`` (bool mask) under id
    ``oid``, with their box, centroid, colour and class score, and ``name`` if given."""
    pts = np.asarray(scene.voxel_coords)[members].astype(np.float64) * scene.voxel_size_m
    probs = np.asarray(scene.voxel_probs)[members, kept.class_index].astype(np.float64)
    return dataclasses.replace(
        kept,
        object_id=oid,
        n_voxels=int(members.sum()),
        bbox_min=pts.min(0),
        bbox_max=pts.max(0),
        centroid=pts.mean(0),
        mean_color=np.asarray(scene.voxel_color)[members].astype(np.float64).mean(0),
        score=float(probs.mean()),
        name=name or kept.name,
        box=None if scene.up is None else upright_box(pts, scene.up),
    )


def applicable(scene: Scene, actions: Iterable[Any]) -> list[dict]:
    """The active actions that still apply to ``scene``, flattened, in order: keys that the
    scene lacks or that an earlier merge took away are dropped, and so is an action left
    with no key (a merge with fewer than two). For logs written by several clients."""
    live = {o.key for o in scene.objects}
    out = []
    for raw in actions:
        a = normalize_action(raw)
        if a is None:
            continue
        if a.get("action") == "forget" and "label" in a and "key" not in a and "keys" not in a:
            out.append(a)
            continue
        try:
            keys = [k for k in dict.fromkeys(_keys_of(a)) if k in live]
        except ConfigError:
            continue
        if a.get("action") == "merge":
            if len(keys) < 2:
                continue
            live.difference_update(keys[1:])
            a = {**a, "keys": keys}
        elif not keys:
            continue
        elif "keys" in a:
            a = {**a, "keys": keys}
        out.append(a)
    return out


def replay_applicable(scene: Scene, actions: Iterable[Any]) -> tuple[Scene, Personalization]:
    """:func:`replay` of the actions of the log that still apply (:func:`applicable`), so a
    log written by several clients (the CLI, the server) replays without tripping over a
    key that an earlier merge took away."""
    return replay(scene, applicable(scene, actions))


def check_action(action: Mapping) -> dict:
    """Validate one action payload (for the store / server before logging it); return it.

    Raises:
        ConfigError: unknown action or malformed payload.
    """
    a = normalize_action(action)
    if a is None:
        raise ConfigError("an undone action cannot be logged")
    if a.get("action") not in ACTIONS:
        raise ConfigError(f"unknown action {a.get('action')!r} (expected one of {ACTIONS})")
    if a["action"] == "forget" and "label" in a and "key" not in a and "keys" not in a:
        return a
    keys = _keys_of(a)
    if a["action"] == "merge" and len(set(keys)) < 2:
        raise ConfigError("merge: needs at least two distinct keys")
    for f in ("name", "label"):
        if a.get(f) is not None and not isinstance(a[f], str):
            raise ConfigError(f"{a['action']}: {f} must be a string")
    return a


__all__ = [
    "ACTIONS",
    "Personalization",
    "Tracked",
    "applicable",
    "check_action",
    "merge_objects",
    "normalize_action",
    "rename",
    "replay",
    "replay_applicable",
]
