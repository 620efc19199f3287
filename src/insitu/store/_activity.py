"""The SQLite-only part of the store: the user's label log and background jobs."""

from __future__ import annotations

import json
import math
import sqlite3
import uuid
from collections.abc import Mapping
from typing import Any

from insitu.errors import ConfigError, Conflict, NotFound
from insitu.store._db import now, parse_time, transaction
from insitu.store._fsutil import dumps
from insitu.store.paths import version_name
from insitu.store.records import JOB_FINISHED, JOB_STATES, Job, Label

INTERRUPTED = "interrupted (server stopped)"
"""The error of a job whose store went away (a crash, a kill) before it finished."""

_LABEL_SELECT = (
    "SELECT l.*, s.name AS space_name, v.idx AS version_idx FROM labels l"
    " JOIN spaces s ON s.id = l.space_id LEFT JOIN versions v ON v.id = l.version_id"
)
_JOB_SELECT = "SELECT j.*, s.name AS space_name FROM jobs j LEFT JOIN spaces s ON s.id = j.space_id"


def _check_text(value: object, what: str, *, max_len: int = 64) -> str:
    if not isinstance(value, str) or not value or len(value) > max_len:
        raise ConfigError(f"{what} must be a non-empty string of at most {max_len} characters")
    return value


def _check_dict(value: object, what: str) -> str:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{what} must be a dict, got {type(value).__name__}")
    return dumps(dict(value), what=what)


def _label(row: sqlite3.Row) -> Label:
    idx = row["version_idx"]
    return Label(
        id=row["id"],
        space=row["space_name"],
        version=None if idx is None else version_name(idx),
        action=row["action"],
        payload=json.loads(row["payload"]),
        created=parse_time(row["created"]),
        undone=parse_time(row["undone"]),
    )


def _job(row: sqlite3.Row) -> Job:
    return Job(
        id=row["id"],
        kind=row["kind"],
        space=row["space_name"],
        state=row["state"],
        progress=row["progress"],
        stage=row["stage"],
        error=row["error"],
        params=json.loads(row["params"]),
        result=None if row["result"] is None else json.loads(row["result"]),
        created=parse_time(row["created"]),
        updated=parse_time(row["updated"]),
    )


class ActivityMixin:
    """Labels and jobs; mixed into :class:`~insitu.store.Store`, which provides the plumbing."""

    # -- labels ---------------------------------------------------------------------------

    def add_label(
        self, space: str, version: str | int | None, action: str, payload: Mapping[str, Any]
    ) -> Label:
        """Append a user action (``"rename"``, ``"merge"``, ``"remember"``, ...) to the log.

        Args:
            space: the space.
            version: the version it applies to, or ``None`` for the whole space.
            action: what kind of action (the learn and server stages define them).
            payload: its arguments, JSON values.
        """
        _check_text(action, "action")
        payload_text = _check_dict(payload, "payload")
        conn = self._conn()
        with transaction(conn):
            srow = self._space_row(conn, space)
            vid = None
            if version is not None:
                vid = self._version_row(conn, srow["id"], srow["name"], version)["id"]
            cur = conn.execute(
                "INSERT INTO labels (space_id, version_id, action, payload, created)"
                " VALUES (?, ?, ?, ?, ?)",
                (srow["id"], vid, action, payload_text, now()),
            )
            return _label(
                conn.execute(_LABEL_SELECT + " WHERE l.id = ?", (cur.lastrowid,)).fetchone()
            )

    def list_labels(
        self, space: str, version: str | int | None = None, *, include_undone: bool = False
    ) -> list[Label]:
        """The space's labels in the order they were made; with ``version``, only those of that
        version; undone ones only when ``include_undone``."""
        conn = self._conn()
        srow = self._space_row(conn, space)
        sql, args = _LABEL_SELECT + " WHERE l.space_id = ?", [srow["id"]]
        if version is not None:
            vrow = self._version_row(conn, srow["id"], srow["name"], version)
            sql, args = sql + " AND l.version_id = ?", [*args, vrow["id"]]
        if not include_undone:
            sql += " AND l.undone IS NULL"
        return [_label(r) for r in conn.execute(sql + " ORDER BY l.id", args)]

    def undo_label(self, space: str, label_id: int) -> Label:
        """Mark a label undone (it stays in the log); return it.

        Raises:
            NotFound: the space has no label ``label_id``.
            Conflict: it is already undone.
        """
        conn = self._conn()
        with transaction(conn):
            srow = self._space_row(conn, space)
            row = conn.execute(
                _LABEL_SELECT + " WHERE l.id = ? AND l.space_id = ?", (label_id, srow["id"])
            ).fetchone()
            if row is None:
                raise NotFound(f"space {srow['name']!r} has no label {label_id!r}")
            if row["undone"] is not None:
                raise Conflict(f"label {label_id} of {srow['name']!r} is already undone")
            conn.execute("UPDATE labels SET undone = ? WHERE id = ?", (now(), label_id))
            return _label(conn.execute(_LABEL_SELECT + " WHERE l.id = ?", (label_id,)).fetchone())

    # -- jobs -----------------------------------------------------------------------------

    def create_job(
        self, kind: str, space: str | None = None, *, params: Mapping[str, Any] | None = None
    ) -> Job:
        """Record a queued job of ``kind`` (``"fuse"``, ``"train"``, ...), owned by this store."""
        _check_text(kind, "job kind")
        params_text = _check_dict({} if params is None else params, "params")
        conn = self._conn()
        job_id = uuid.uuid4().hex
        with transaction(conn):
            space_id = None if space is None else self._space_row(conn, space)["id"]
            t = now()
            conn.execute(
                "INSERT INTO jobs (id, kind, space_id, state, params, owner, created, updated)"
                " VALUES (?, ?, ?, 'queued', ?, ?, ?, ?)",
                (job_id, kind, space_id, params_text, self._owner.token, t, t),
            )
        return self.get_job(job_id)

    def update_job(
        self,
        job_id: str,
        *,
        state: str | None = None,
        progress: float | None = None,
        stage: str | None = None,
        error: str | None = None,
        result: Mapping[str, Any] | None = None,
    ) -> Job:
        """Report a job's progress or outcome. Setting ``state="running"`` makes this store
        its owner (so a crash of this process fails it); ``"done"`` sets progress to 1.

        Raises:
            NotFound: no such job (or its space was deleted).
            Conflict: the job has already finished (done, failed or cancelled), e.g. it was
                cancelled meanwhile: the worker should stop.
            ConfigError: an invalid state or progress outside [0, 1].
        """
        sets: dict[str, Any] = {}
        if state is not None:
            if state not in JOB_STATES:
                raise ConfigError(
                    f"job state must be one of {', '.join(JOB_STATES)}, got {state!r}"
                )
            sets["state"] = state
            if state == "running":
                sets["owner"] = self._owner.token
            if state == "done" and progress is None:
                progress = 1.0
        if progress is not None:
            if (
                isinstance(progress, bool)
                or not isinstance(progress, int | float)
                or not (math.isfinite(progress) and 0 <= progress <= 1)
            ):
                raise ConfigError(f"job progress must be between 0 and 1, got {progress!r}")
            sets["progress"] = float(progress)
        if stage is not None:
            if not isinstance(stage, str) or len(stage) > 200:
                raise ConfigError("job stage must be a string of at most 200 characters")
            sets["stage"] = stage
        if error is not None:
            sets["error"] = str(error)
        if result is not None:
            sets["result"] = _check_dict(result, "job result")
        conn = self._conn()
        with transaction(conn):
            row = conn.execute("SELECT state FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                raise NotFound(f"no job {job_id!r}")
            if row["state"] in JOB_FINISHED:
                raise Conflict(f"job {job_id} has already finished ({row['state']})")
            sets["updated"] = now()
            assignments = ", ".join(f"{k} = ?" for k in sets)
            conn.execute(f"UPDATE jobs SET {assignments} WHERE id = ?", (*sets.values(), job_id))
        return self.get_job(job_id)

    def get_job(self, job_id: str) -> Job:
        row = self._conn().execute(_JOB_SELECT + " WHERE j.id = ?", (job_id,)).fetchone()
        if row is None:
            raise NotFound(f"no job {job_id!r}")
        return _job(row)

    def list_jobs(self, space: str | None = None) -> list[Job]:
        """All jobs (or those of one space), oldest first."""
        conn = self._conn()
        if space is None:
            rows = conn.execute(_JOB_SELECT + " ORDER BY j.created, j.rowid")
        else:
            sid = self._space_row(conn, space)["id"]
            rows = conn.execute(
                _JOB_SELECT + " WHERE j.space_id = ? ORDER BY j.created, j.rowid", (sid,)
            )
        return [_job(r) for r in rows]
