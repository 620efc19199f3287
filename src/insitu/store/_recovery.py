"""Crash recovery: make the SQLite index and the folders agree again.

The folders are the truth for spaces and versions, SQLite for labels and jobs. Every writer
finishes its files before the step that makes them visible (a rename, a commit), so what a
crash leaves is either invisible debris or a complete folder that was not yet indexed.
"""

from __future__ import annotations

import json
import logging
import os
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from insitu.errors import ConfigError
from insitu.store import _versions
from insitu.store._activity import INTERRUPTED
from insitu.store._db import now, transaction
from insitu.store._fsutil import read_json, remove_tree
from insitu.store._locks import owner_alive, reap_owners
from insitu.store.paths import (
    SPACE_FILE,
    STAGING,
    check_space_name,
    version_folders,
    version_name,
)

if TYPE_CHECKING:
    from insitu.store.store import Store

log = logging.getLogger(__name__)


@dataclass
class RecoveryReport:
    """What :meth:`Store.recover <insitu.store.Store.recover>` changed."""

    removed: list[str] = field(default_factory=list)
    """Staging folders and trash of stores that are gone."""
    registered_spaces: list[str] = field(default_factory=list)
    dropped_spaces: list[str] = field(default_factory=list)
    """Indexed spaces whose folder was missing."""
    registered_versions: list[str] = field(default_factory=list)
    """``space/vNNN`` folders that were complete but not indexed (renamed, then a crash)."""
    dropped_versions: list[str] = field(default_factory=list)
    """Indexed versions whose folder was missing."""
    failed_jobs: list[str] = field(default_factory=list)
    finished_jobs: list[str] = field(default_factory=list)
    """Jobs marked done because the version they made exists (a crash after it was written,
    before the job's record said so); their result names the version."""
    ignored: list[str] = field(default_factory=list)
    """Folders left alone because they are not recognisably the store's, with the reason."""

    @property
    def changed(self) -> bool:
        return any(getattr(self, f) for f in self.__dataclass_fields__)


class _Owners:
    def __init__(self, store: Store):
        self._dir = store._internal("owners")
        self._cache = {store._owner.token: True}

    def alive(self, token: str) -> bool:
        if token not in self._cache:
            self._cache[token] = bool(token) and owner_alive(self._dir, token)
        return self._cache[token]


def recover(store: Store) -> RecoveryReport:
    report = RecoveryReport()
    reap_owners(store._internal("owners"), keep=store._owner.token)
    owners = _Owners(store)
    conn = store._conn()
    names = {r[0].lower(): r[0] for r in conn.execute("SELECT name FROM spaces")}
    for entry in os.scandir(store.data_dir):
        if not entry.is_dir(follow_symlinks=False) or entry.name.startswith("."):
            continue
        try:
            check_space_name(entry.name)
        except ConfigError as exc:
            report.ignored.append(f"{entry.path}: {exc}")
            continue
        names.setdefault(entry.name.lower(), entry.name)
    for name in sorted(names.values()):
        with store._space_lock(name):
            _recover_space(store, conn, name, owners, report)
    _fail_orphan_jobs(conn, owners, report)
    _finish_jobs_with_versions(conn, report)
    _remove_dead(store._internal("trash"), owners, report)
    for line in (
        report.removed
        + report.registered_versions
        + report.dropped_versions
        + [f"job {j} made its version: done" for j in report.finished_jobs]
    ):
        log.info("recovery: %s", line)
    for line in report.ignored:
        log.warning("recovery: left alone %s", line)
    return report


def _recover_space(
    store: Store, conn: sqlite3.Connection, name: str, owners: _Owners, report: RecoveryReport
) -> None:
    row = conn.execute("SELECT * FROM spaces WHERE name = ?", (name,)).fetchone()
    if row is None:
        row = _register_space(conn, store.data_dir / name, report)
        if row is None:
            return
    folder = store.data_dir / row["name"]
    if not folder.is_dir():
        with transaction(conn):
            conn.execute("DELETE FROM spaces WHERE id = ?", (row["id"],))
        report.dropped_spaces.append(row["name"])
        return
    _remove_dead(folder / STAGING, owners, report)
    rows = conn.execute("SELECT id, idx FROM versions WHERE space_id = ?", (row["id"],))
    indexed = {r["idx"]: r["id"] for r in rows}
    on_disk = version_folders(folder)
    with transaction(conn):
        for idx, version_id in sorted(indexed.items()):
            if idx not in on_disk:
                conn.execute("DELETE FROM versions WHERE id = ?", (version_id,))
                report.dropped_versions.append(f"{row['name']}/v{idx:03d}")
        for idx, path in sorted(on_disk.items()):
            if idx not in indexed:
                _register_version(conn, row, idx, path, report)
        if on_disk:
            conn.execute(
                "UPDATE spaces SET next_index = MAX(next_index, ?) WHERE id = ?",
                (max(on_disk) + 1, row["id"]),
            )


def _register_space(conn: sqlite3.Connection, folder: Path, report: RecoveryReport):
    meta = read_json(folder / SPACE_FILE)
    if not (isinstance(meta, dict) and meta.get("name") == folder.name):
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()  # a create_space that crashed right after mkdir
        else:
            report.ignored.append(f"{folder}: no valid {SPACE_FILE}")
        return None
    with transaction(conn):
        conn.execute(
            "INSERT INTO spaces (name, description, created) VALUES (?, ?, ?)",
            (folder.name, str(meta.get("description", "")), str(meta.get("created") or now())),
        )
    report.registered_spaces.append(folder.name)
    return conn.execute("SELECT * FROM spaces WHERE name = ?", (folder.name,)).fetchone()


def _register_version(
    conn: sqlite3.Connection, space: sqlite3.Row, idx: int, path: Path, report: RecoveryReport
) -> None:
    found = _versions.read_folder(path, space=space["name"], index=idx)
    if isinstance(found, str):
        report.ignored.append(f"{path}: {found}")
        return
    manifest, objects = found
    _versions.insert_version(conn, space["id"], manifest, objects)
    report.registered_versions.append(f"{space['name']}/{path.name}")


def _remove_dead(folder: Path, owners: _Owners, report: RecoveryReport) -> None:
    """Remove entries ``<token>-...`` of ``folder`` whose owning store is gone."""
    try:
        entries = list(os.scandir(folder))
    except FileNotFoundError:
        return
    for entry in entries:
        token = entry.name.split("-", 1)[0]
        if not owners.alive(token):
            remove_tree(Path(entry.path))
            report.removed.append(entry.path)


def _fail_orphan_jobs(conn: sqlite3.Connection, owners: _Owners, report: RecoveryReport) -> None:
    rows = conn.execute(
        "SELECT id, owner FROM jobs WHERE state IN ('queued', 'running')"
    ).fetchall()
    dead = [(r["id"], r["owner"]) for r in rows if not owners.alive(r["owner"] or "")]
    if not dead:
        return
    with transaction(conn):
        t = now()
        for job_id, owner in dead:
            # Unless a live store claimed it meanwhile (that changes the owner).
            cur = conn.execute(
                "UPDATE jobs SET state = 'failed', error = ?, updated = ?"
                " WHERE id = ? AND owner IS ? AND state IN ('queued', 'running')",
                (INTERRUPTED, t, job_id, owner),
            )
            if cur.rowcount:
                report.failed_jobs.append(job_id)


def _finish_jobs_with_versions(conn: sqlite3.Connection, report: RecoveryReport) -> None:
    """A job interrupted by a crash whose version was nevertheless completed (named by the
    manifest's ``job``) is done, with the result a finished job would have had: a client
    that trusted "failed" would upload again and get the version twice."""
    rows = conn.execute(
        "SELECT j.id, v.idx, v.id AS version_id FROM jobs j"
        " JOIN versions v ON v.space_id = j.space_id AND json_extract(v.manifest, '$.job') = j.id"
        " WHERE j.state = 'failed' AND j.error = ?",
        (INTERRUPTED,),
    ).fetchall()
    if not rows:
        return
    with transaction(conn):
        t = now()
        for row in rows:
            (n_objects,) = conn.execute(
                "SELECT COUNT(*) FROM objects WHERE version_id = ?", (row["version_id"],)
            ).fetchone()
            result = {
                "version": version_name(row["idx"]),
                "n_objects": n_objects,
                "recovered": True,
            }
            cur = conn.execute(
                "UPDATE jobs SET state = 'done', progress = 1.0, stage = 'done', error = NULL,"
                " result = ?, updated = ? WHERE id = ? AND state = 'failed'",
                (json.dumps(result), t, row["id"]),
            )
            if cur.rowcount:
                report.finished_jobs.append(row["id"])
