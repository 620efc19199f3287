"""Version folders: the draft a pipeline fills, the manifest the store adds, the index rows."""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from insitu import __version__
from insitu.errors import ConfigError
from insitu.store import objects as objects_mod
from insitu.store._db import parse_time
from insitu.store._fsutil import dumps, read_json
from insitu.store.paths import MANIFEST, OBJECTS, version_name
from insitu.store.records import Version

FORMAT = "insitu-version"
FORMAT_VERSION = 1
STORE_KEYS = tuple("format format_version space version index capture_name created files".split())
"""Manifest keys the store owns; ``software`` (``"insitu <version>"``) is filled in unless
given. ``files`` maps every file of the folder but ``manifest.json`` to its size in bytes."""


@dataclass
class VersionDraft:
    """A version being written. Put files under :attr:`path` (any layout; ``manifest.json``
    is the store's), set :attr:`manifest`, and give the objects either as :attr:`objects` or
    as an ``objects.json`` list written into :attr:`path` (as ``save_scene`` does); the store
    publishes the version when the ``with`` block ends."""

    space: str
    capture_name: str
    path: Path
    """An empty staging folder on the same disk as the space."""
    manifest: dict[str, Any] = field(default_factory=dict)
    """Encoder name, vocabulary, voxel size, frame count, timings, ...: JSON values (numpy
    arrays and scalars are converted)."""
    objects: list[dict[str, Any]] = field(default_factory=list)
    """Object records, see :data:`insitu.store.objects.REQUIRED`; the store writes them to
    ``objects.json``. Leave empty when the pipeline wrote ``objects.json`` itself."""
    version: Version | None = None
    """The stored version, set once the ``with`` block has ended without an exception."""


def check_draft(draft: VersionDraft) -> tuple[dict[str, Any], list[dict[str, Any]], bool]:
    """The caller's manifest, the checked objects and whether the store must write
    ``objects.json`` (it does unless the pipeline wrote it, e.g. with ``save_scene``), or
    :class:`ConfigError`."""
    if not isinstance(draft.manifest, Mapping):
        raise ConfigError(f"draft.manifest must be a dict, got {type(draft.manifest).__name__}")
    clash = [k for k in STORE_KEYS if k in draft.manifest]
    if clash:
        raise ConfigError(f"manifest keys {', '.join(clash)} are reserved for the store")
    dumps(draft.manifest, what="draft.manifest")
    if (draft.path / MANIFEST).exists():
        raise ConfigError(
            f"{draft.path / MANIFEST}: the store writes {MANIFEST} itself "
            "(set draft.manifest instead)"
        )
    if not isinstance(draft.capture_name, str):
        raise ConfigError("capture_name must be a string")
    objects_file = draft.path / OBJECTS
    if not objects_file.exists():
        return dict(draft.manifest), objects_mod.check_objects(draft.objects), True
    if draft.objects:
        raise ConfigError(
            f"{objects_file} exists and draft.objects is set: give the objects one way only"
        )
    written = read_json(objects_file)
    if not isinstance(written, list):
        raise ConfigError(f"{objects_file}: not a JSON list of object records")
    try:
        return dict(draft.manifest), objects_mod.check_objects(written), False
    except ConfigError as exc:
        raise ConfigError(f"{objects_file}: {exc}") from None


def build_manifest(
    user: Mapping[str, Any],
    *,
    space: str,
    index: int,
    capture_name: str,
    created: str,
    files: Mapping[str, int],
) -> dict[str, Any]:
    head = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "space": space,
        "version": version_name(index),
        "index": index,
        "capture_name": capture_name,
        "created": created,
        "software": f"insitu {__version__}",
    }
    return {**head, **user, "files": dict(files)}


def manifest_problem(manifest: Any, *, space: str, index: int) -> str | None:
    """Why a folder's manifest cannot be registered as ``space``/``vNNN``, or ``None``."""
    if not isinstance(manifest, dict):
        return f"{MANIFEST} is missing or not a JSON object"
    if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
        return f"{MANIFEST} is not {FORMAT} version {FORMAT_VERSION}"
    if manifest.get("index") != index:
        return f"{MANIFEST} says index {manifest.get('index')!r}, the folder says {index}"
    if str(manifest.get("space", "")).lower() != space.lower():
        return f"{MANIFEST} belongs to space {manifest.get('space')!r}"
    if not isinstance(manifest.get("created"), str):
        return f"{MANIFEST} has no creation time"
    return None


def read_folder(path: Path, *, space: str, index: int) -> tuple[dict, list[dict]] | str:
    """``(manifest, objects)`` of a complete version folder, or why it is not one."""
    manifest = read_json(path / MANIFEST)
    problem = manifest_problem(manifest, space=space, index=index)
    if problem:
        return problem
    objects = read_json(path / OBJECTS)
    if not isinstance(objects, list):
        return f"{OBJECTS} is missing or not a JSON list"
    try:
        return manifest, objects_mod.check_objects(objects)
    except ConfigError as exc:
        return f"{OBJECTS}: {exc}"


def insert_version(
    conn: sqlite3.Connection, space_id: int, manifest: Mapping[str, Any], objects: list[dict]
) -> int:
    """Insert one version and its objects (inside the caller's transaction); return its id."""
    cur = conn.execute(
        "INSERT INTO versions (space_id, idx, capture_name, manifest, created)"
        " VALUES (?, ?, ?, ?, ?)",
        (
            space_id,
            manifest["index"],
            str(manifest.get("capture_name", "")),
            dumps(manifest, what="manifest"),
            manifest["created"],
        ),
    )
    version_id = cur.lastrowid
    conn.executemany(
        "INSERT INTO objects (version_id, key, class_name, name, n_voxels, data)"
        " VALUES (?, ?, ?, ?, ?, ?)",
        [(version_id, *objects_mod.row_values(o)) for o in objects],
    )
    conn.execute(
        "UPDATE spaces SET next_index = MAX(next_index, ?) WHERE id = ?",
        (manifest["index"] + 1, space_id),
    )
    return version_id


VERSION_SELECT = (
    "SELECT v.*, (SELECT COUNT(*) FROM objects o WHERE o.version_id = v.id) AS n_objects"
    " FROM versions v"
)


def version_from_row(row: sqlite3.Row, *, space: str, space_dir: Path) -> Version:
    name = version_name(row["idx"])
    return Version(
        space=space,
        name=name,
        index=row["idx"],
        path=space_dir / name,
        capture_name=row["capture_name"],
        created=parse_time(row["created"]),
        manifest=json.loads(row["manifest"]),
        n_objects=row["n_objects"],
    )
