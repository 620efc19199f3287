"""What the store returns: frozen snapshots of spaces, versions, labels and jobs.

Objects are plain ``dict`` records (the scene stage decides their fields beyond the few the
store indexes, see :func:`insitu.store.objects.check_object`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

JobState = Literal["queued", "running", "done", "failed", "cancelled"]
JOB_STATES: tuple[str, ...] = ("queued", "running", "done", "failed", "cancelled")
JOB_FINISHED: tuple[str, ...] = ("done", "failed", "cancelled")


def _public(record: Any) -> dict[str, Any]:
    out = {}
    for field in dataclasses.fields(record):
        value = getattr(record, field.name)
        if isinstance(value, datetime):
            value = value.isoformat()
        elif isinstance(value, Path):
            value = str(value)
        out[field.name] = value
    return out


@dataclass(frozen=True)
class Space:
    """A named place; its versions are the scans of it, oldest first."""

    name: str
    description: str
    created: datetime
    path: Path
    """The space's folder ``<data>/<name>``."""
    n_versions: int

    def to_dict(self) -> dict[str, Any]:
        return _public(self)


@dataclass(frozen=True)
class Version:
    """One processed capture of a space, stored in the folder ``path`` (read-only by contract)."""

    space: str
    name: str
    """``"v000"``, ``"v001"``, ... in the order the captures were stored."""
    index: int
    path: Path
    capture_name: str
    created: datetime
    manifest: dict[str, Any]
    """The folder's ``manifest.json``: what the pipeline wrote plus the store's fields
    (``format``, ``space``, ``version``, ``index``, ``capture_name``, ``created``,
    ``software``, ``files``)."""
    n_objects: int

    def to_dict(self) -> dict[str, Any]:
        return _public(self)


@dataclass(frozen=True)
class Label:
    """One user action (rename, merge, remember, ...) in the space's log."""

    id: int
    space: str
    version: str | None
    """The version it applies to; ``None`` for the whole space."""
    action: str
    payload: dict[str, Any]
    created: datetime
    undone: datetime | None
    """When it was undone; ``None`` while it is in effect."""

    @property
    def active(self) -> bool:
        return self.undone is None

    def to_dict(self) -> dict[str, Any]:
        return _public(self)


@dataclass(frozen=True)
class Job:
    """A piece of long work (fusion, training) and how far it got."""

    id: str
    kind: str
    space: str | None
    state: JobState
    progress: float
    """0 to 1."""
    stage: str
    error: str | None
    params: dict[str, Any]
    result: dict[str, Any] | None
    created: datetime
    updated: datetime

    @property
    def finished(self) -> bool:
        return self.state in JOB_FINISHED

    def to_dict(self) -> dict[str, Any]:
        return _public(self)
