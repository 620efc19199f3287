"""Object records: the fields the store indexes and checks; any others are kept as given."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from typing import Any

from insitu.errors import ConfigError
from insitu.store._fsutil import dumps, finite_vector

REQUIRED = ("key", "class_name", "n_voxels", "centroid", "bbox_min", "bbox_max")
"""Fields every object record has; ``name`` (a user-given name, ``None`` if unset) is optional.
``centroid``, ``bbox_min`` and ``bbox_max`` are 3 world coordinates in metres."""


def check_object(obj: Mapping[str, Any], *, where: str) -> dict[str, Any]:
    """A JSON-clean copy of ``obj`` (arrays become lists, ``name`` defaults to ``None``).

    Raises:
        ConfigError: a required field is missing or has the wrong type; the message names
            ``where`` and the field.
    """
    if not isinstance(obj, Mapping):
        raise ConfigError(f"{where}: an object record must be a dict, got {type(obj).__name__}")
    missing = [f for f in REQUIRED if f not in obj]
    if missing:
        raise ConfigError(f"{where}: missing field(s) {', '.join(missing)}")
    rec: dict[str, Any] = json.loads(dumps(dict(obj), what=where))
    rec.setdefault("name", None)
    problems = []
    if not isinstance(rec["key"], str) or not rec["key"]:
        problems.append(f"key must be a non-empty string, got {rec['key']!r}")
    if not isinstance(rec["class_name"], str) or not rec["class_name"]:
        problems.append(f"class_name must be a non-empty string, got {rec['class_name']!r}")
    if rec["name"] is not None and not isinstance(rec["name"], str):
        problems.append(f"name must be a string or None, got {rec['name']!r}")
    n = rec["n_voxels"]
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        problems.append(f"n_voxels must be an integer >= 0, got {n!r}")
    for field in ("centroid", "bbox_min", "bbox_max"):
        if not finite_vector(rec[field], n=3):
            problems.append(f"{field} must be 3 finite numbers, got {rec[field]!r}")
    if problems:
        raise ConfigError(f"{where}: " + "; ".join(problems))
    return rec


def check_objects(objects: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Check every record and that keys are unique within the version."""
    records = [check_object(o, where=f"object #{i}") for i, o in enumerate(objects)]
    seen: set[str] = set()
    for rec in records:
        if rec["key"] in seen:
            raise ConfigError(f"object key {rec['key']!r} occurs more than once")
        seen.add(rec["key"])
    return records


def row_values(rec: Mapping[str, Any]) -> tuple[str, str, str | None, int, str]:
    """``(key, class_name, name, n_voxels, data)`` for the ``objects`` table."""
    return (
        rec["key"],
        rec["class_name"],
        rec["name"],
        rec["n_voxels"],
        dumps(rec, what=f"object {rec['key']!r}"),
    )
