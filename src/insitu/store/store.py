"""The :class:`Store`: spaces, versions and objects over one data directory."""

from __future__ import annotations

import contextlib
import difflib
import json
import operator
import os
import sqlite3
import threading
import uuid
import weakref
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from insitu.errors import ConfigError, Conflict, InsituError, NotFound
from insitu.store import _recovery, _versions
from insitu.store._activity import ActivityMixin
from insitu.store._db import connect, initialise, now, parse_time, transaction
from insitu.store._fsutil import fsync_dir, fsync_tree, remove_tree, write_json
from insitu.store._locks import OwnerLock, file_lock
from insitu.store._recovery import RecoveryReport
from insitu.store._versions import VersionDraft
from insitu.store.objects import check_object, row_values
from insitu.store.paths import (
    DB_NAME,
    INTERNAL,
    MANIFEST,
    OBJECTS,
    SPACE_FILE,
    STAGING,
    check_space_name,
    resolve_data_dir,
    version_folders,
    version_name,
)
from insitu.store.records import Space, Version

SPACE_FORMAT = "insitu-space"
_SPACE_SELECT = (
    "SELECT s.*, (SELECT COUNT(*) FROM versions v WHERE v.space_id = s.id) AS n_versions"
    " FROM spaces s"
)


class _Holder:
    # sqlite3.Connection takes no weak references; this wrapper does, so close() can reach
    # every thread's connection while a finished thread's one is still freed with it.
    def __init__(self, conn: sqlite3.Connection):
        self.conn = conn


class Store(ActivityMixin):
    """All spaces under one data directory, indexed in ``<data>/insitu.sqlite``.

    Safe to share between threads (each thread gets its own SQLite connection) and to open
    from several processes at once (WAL journal, busy timeout, per-space file locks). Opening
    runs :meth:`recover`, which repairs what a crash left behind. Do not carry a store across
    ``fork``; open a new one in the child.

    Args:
        data_dir: see :func:`~insitu.store.resolve_data_dir`; created if missing.
        recover: run :meth:`recover` on open (turn off only to inspect a broken directory).

    Example:
        >>> with Store(tmp) as store:                          # doctest: +SKIP
        ...     store.create_space("kitchen")
        ...     with store.new_version("kitchen", capture_name="scan-1") as draft:
        ...         np.save(draft.path / "features.npy", features)
        ...         draft.manifest = {"encoder": "bridge", "voxel_size_m": 0.04}
        ...     store.get_version("kitchen", "latest").path / "features.npy"
    """

    def __init__(self, data_dir: str | os.PathLike[str] | None = None, *, recover: bool = True):
        self.data_dir = resolve_data_dir(data_dir)
        if self.data_dir.exists() and not self.data_dir.is_dir():
            raise ConfigError(f"data directory {self.data_dir} exists and is not a folder")
        for sub in ("locks", "owners", "trash"):
            (self.data_dir / INTERNAL / sub).mkdir(parents=True, exist_ok=True)
        self.db_path = self.data_dir / DB_NAME
        self._local = threading.local()
        self._holders: weakref.WeakSet[_Holder] = weakref.WeakSet()
        self._holders_guard = threading.Lock()
        self._closed = False
        self._watch: sqlite3.Connection | None = None
        self._watch_lock = threading.Lock()
        self._owner = OwnerLock(self._internal("owners"))
        self._finalizer = weakref.finalize(self, self._owner.release)
        try:
            initialise(self._conn(), self.db_path)
            if recover:
                self.recover()
        except BaseException:
            self.close()
            raise

    # -- plumbing -------------------------------------------------------------------------

    def close(self) -> None:
        """Close every thread's connection and release the owner lock (idempotent). Jobs this
        store was running are marked failed by the next store that opens the directory."""
        self._closed = True
        with self._holders_guard:
            holders = list(self._holders)
        for holder in holders:
            with contextlib.suppress(sqlite3.Error):
                holder.conn.close()
        with self._watch_lock:
            if self._watch is not None:
                with contextlib.suppress(sqlite3.Error):
                    self._watch.close()
        self._finalizer()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Store({str(self.data_dir)!r})"

    def _conn(self) -> sqlite3.Connection:
        if self._closed:
            raise InsituError(f"{self!r} is closed")
        holder = getattr(self._local, "holder", None)
        if holder is None:
            holder = _Holder(connect(self.db_path))
            self._local.holder = holder
            with self._holders_guard:
                self._holders.add(holder)
        return holder.conn

    def revision(self) -> int:
        """A number that changes whenever a change to the index is committed, by any thread
        or process: SQLite's ``data_version`` of a connection of this store that never
        writes (every other connection is "another" to it). Read it before the records it
        vouches for; a cache of records is current while it is unchanged."""
        if self._closed:
            raise InsituError(f"{self!r} is closed")
        with self._watch_lock:
            if self._watch is None:
                self._watch = connect(self.db_path)
            return int(self._watch.execute("PRAGMA data_version").fetchone()[0])

    def _internal(self, sub: str) -> Path:
        return self.data_dir / INTERNAL / sub

    def _space_lock(self, name: str) -> contextlib.AbstractContextManager[None]:
        # Keyed by the lower-case name: names are unique regardless of case.
        return file_lock(self._internal("locks") / f"{name.lower()}.lock")

    def _trash_path(self, what: str) -> Path:
        return self._internal("trash") / f"{self._owner.token}-{uuid.uuid4().hex}-{what}"

    def _space_row(self, conn: sqlite3.Connection, name: str) -> sqlite3.Row:
        check_space_name(name)
        row = conn.execute(_SPACE_SELECT + " WHERE s.name = ?", (name,)).fetchone()
        if row is None:
            names = [r[0] for r in conn.execute("SELECT name FROM spaces ORDER BY name")]
            known = ", ".join(names[:20]) + (" ..." if len(names) > 20 else "") or "none"
            raise NotFound(
                f"no space named {name!r} in {self.data_dir}{did_you_mean(name, names)} "
                f"(spaces: {known})"
            )
        return row

    def _space_record(self, row: sqlite3.Row) -> Space:
        return Space(
            name=row["name"],
            description=row["description"],
            created=parse_time(row["created"]),
            path=self.data_dir / row["name"],
            n_versions=row["n_versions"],
        )

    @staticmethod
    def _move_inside(conn: sqlite3.Connection, statement: str, args: tuple, src: Path, dst: Path):
        """Run a DELETE and move ``src`` to ``dst`` as one step: if the transaction fails the
        folder is moved back; a crash in between leaves a row without its folder, which
        recovery drops, so what the user deleted never comes back."""
        moved = False
        try:
            with transaction(conn):
                conn.execute(statement, args)
                if src.is_dir():
                    os.rename(src, dst)
                    moved = True
                    fsync_dir(src.parent)  # durable before the commit, or it could come back
                    fsync_dir(dst.parent)
        except BaseException:
            if moved:
                os.rename(dst, src)
            raise

    # -- spaces ---------------------------------------------------------------------------

    def create_space(self, name: str, *, description: str = "") -> Space:
        """Create an empty space ``<data>/<name>``.

        Raises:
            ConfigError: the name is invalid (the message says why).
            Conflict: a space of that name (in any letter case) exists, or a folder that is
                not a space is in the way.
        """
        check_space_name(name)
        if not isinstance(description, str):
            raise ConfigError("description must be a string")
        folder = self.data_dir / name
        with self._space_lock(name):
            conn = self._conn()
            row = conn.execute("SELECT name FROM spaces WHERE name = ?", (name,)).fetchone()
            if row is not None:
                raise Conflict(f"space {row['name']!r} already exists in {self.data_dir}")
            if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
                raise Conflict(f"{folder} exists and is not an insitu space; move it away")
            created = now()
            made = not folder.exists()
            try:
                with transaction(conn):
                    conn.execute(
                        "INSERT INTO spaces (name, description, created) VALUES (?, ?, ?)",
                        (name, description, created),
                    )
                    folder.mkdir(exist_ok=True)
                    meta = {"format": SPACE_FORMAT, "name": name, "description": description}
                    write_json(folder / SPACE_FILE, {**meta, "created": created}, what="space")
                    fsync_dir(folder)
                    fsync_dir(self.data_dir)
            except BaseException:
                if made:
                    remove_tree(folder)
                raise
            return self._space_record(self._space_row(conn, name))

    def list_spaces(self) -> list[Space]:
        """Every space, by name."""
        conn = self._conn()
        rows = conn.execute(_SPACE_SELECT + " ORDER BY s.name COLLATE NOCASE").fetchall()
        return [self._space_record(r) for r in rows]

    def get_space(self, name: str) -> Space:
        """The space called ``name`` (any letter case); :class:`NotFound` lists the others."""
        return self._space_record(self._space_row(self._conn(), name))

    def delete_space(self, name: str, *, if_idle: bool = False) -> None:
        """Delete a space with all its versions, objects, labels, jobs and in-situ model.

        Args:
            if_idle: refuse while one of its jobs is queued or running (in a live process:
                a store that is gone had its jobs marked failed when this one opened).

        Raises:
            NotFound: no such space (the message suggests the closest name).
            Conflict: ``if_idle`` and a job of the space is unfinished; cancel it first.
        """
        with self._space_lock(name):
            conn = self._conn()
            row = self._space_row(conn, name)
            busy = [j.id for j in self.list_jobs(row["name"]) if not j.finished]
            if if_idle and busy:
                raise Conflict(
                    f"space {row['name']!r} has unfinished jobs ({', '.join(busy)}); "
                    "cancel them first"
                )
            trash = self._trash_path(row["name"])
            folder = self.data_dir / row["name"]
            self._move_inside(conn, "DELETE FROM spaces WHERE id = ?", (row["id"],), folder, trash)
        remove_tree(trash)

    # -- versions -------------------------------------------------------------------------

    @contextlib.contextmanager
    def new_version(self, space: str, *, capture_name: str = "") -> Iterator[VersionDraft]:
        """Write a new version of ``space``; it appears only once the block ends normally.

        The block gets a :class:`VersionDraft` whose ``path`` is an empty staging folder.
        On normal exit the store checks the objects, writes ``objects.json`` (unless the
        pipeline wrote it), fsyncs everything, takes the next
        number under the space lock, writes ``manifest.json``, renames the folder to
        ``<space>/vNNN`` and indexes it in one SQLite transaction; ``draft.version`` is then
        set. On an exception the staging folder is removed and the exception propagates.

        Raises:
            NotFound: no such space (or it was deleted while the version was written).
            ConfigError: the manifest or an object record is invalid.
        """
        conn = self._conn()
        name = self._space_row(conn, space)["name"]
        staging = self.data_dir / name / STAGING
        staging.mkdir(exist_ok=True)
        path = staging / f"{self._owner.token}-{uuid.uuid4().hex}"
        path.mkdir()
        draft = VersionDraft(space=name, capture_name=capture_name, path=path)
        try:
            yield draft
            draft.version = self._publish(draft)
        except BaseException:
            remove_tree(path)
            raise

    def _publish(self, draft: VersionDraft) -> Version:
        if not draft.path.is_dir():
            raise NotFound(f"space {draft.space!r} was deleted while a version was written")
        manifest, objects, write_objects = _versions.check_draft(draft)
        if write_objects:
            write_json(draft.path / OBJECTS, objects, what="objects")
        files = fsync_tree(draft.path)
        space_dir = draft.path.parent.parent
        with self._space_lock(draft.space):
            conn = self._conn()
            row = self._space_row(conn, draft.space)
            if not draft.path.is_dir():
                raise NotFound(f"space {draft.space!r} was deleted while a version was written")
            on_disk = version_folders(space_dir)
            index = max(row["next_index"], max(on_disk, default=-1) + 1)
            full = _versions.build_manifest(
                manifest,
                space=row["name"],
                index=index,
                capture_name=draft.capture_name,
                created=now(),
                files=files,
            )
            write_json(draft.path / MANIFEST, full, what="manifest")
            fsync_dir(draft.path)
            target = space_dir / version_name(index)
            os.rename(draft.path, target)
            fsync_dir(space_dir)
            try:
                with transaction(conn):
                    _versions.insert_version(conn, row["id"], full, objects)
            except BaseException:
                os.rename(target, draft.path)  # new_version's cleanup removes it
                raise
            return self.get_version(draft.space, index)

    def _version_row(self, conn: sqlite3.Connection, space_id: int, space: str, version: Any):
        if version == "latest":
            row = conn.execute(
                _versions.VERSION_SELECT + " WHERE space_id = ? ORDER BY idx DESC LIMIT 1",
                (space_id,),
            ).fetchone()
        else:
            row = conn.execute(
                _versions.VERSION_SELECT + " WHERE space_id = ? AND idx = ?",
                (space_id, _version_index(version)),
            ).fetchone()
        if row is None:
            sql = "SELECT idx FROM versions WHERE space_id = ? ORDER BY idx"
            names = [version_name(r[0]) for r in conn.execute(sql, (space_id,))]
            raise NotFound(
                f"space {space!r} has no version {version!r} "
                f"(versions: {', '.join(names) if names else 'none'})"
            )
        return row

    def list_versions(self, space: str) -> list[Version]:
        """The versions of ``space``, oldest first."""
        conn = self._conn()
        srow = self._space_row(conn, space)
        rows = conn.execute(
            _versions.VERSION_SELECT + " WHERE space_id = ? ORDER BY idx", (srow["id"],)
        ).fetchall()
        space_dir = self.data_dir / srow["name"]
        return [
            _versions.version_from_row(r, space=srow["name"], space_dir=space_dir) for r in rows
        ]

    def get_version(self, space: str, version: str | int) -> Version:
        """One version, by name (``"v003"``), number (``3``) or ``"latest"``."""
        conn = self._conn()
        srow = self._space_row(conn, space)
        row = self._version_row(conn, srow["id"], srow["name"], version)
        space_dir = self.data_dir / srow["name"]
        return _versions.version_from_row(row, space=srow["name"], space_dir=space_dir)

    def delete_version(self, space: str, version: str | int) -> None:
        """Delete a version with its objects and labels. Its number is not reused."""
        with self._space_lock(space):
            conn = self._conn()
            srow = self._space_row(conn, space)
            row = self._version_row(conn, srow["id"], srow["name"], version)
            name = version_name(row["idx"])
            folder = self.data_dir / srow["name"] / name
            trash = self._trash_path(f"{srow['name']}-{name}")
            self._move_inside(
                conn, "DELETE FROM versions WHERE id = ?", (row["id"],), folder, trash
            )
        remove_tree(trash)

    # -- objects --------------------------------------------------------------------------

    def list_objects(
        self,
        space: str,
        version: str | int,
        *,
        class_name: str | None = None,
        name: str | None = None,
    ) -> list[dict[str, Any]]:
        """The object records of a version in the order they were stored, optionally only
        those with exactly this ``class_name`` and/or user-given ``name``."""
        conn = self._conn()
        srow = self._space_row(conn, space)
        vrow = self._version_row(conn, srow["id"], srow["name"], version)
        sql, args = "SELECT data FROM objects WHERE version_id = ?", [vrow["id"]]
        if class_name is not None:
            sql, args = sql + " AND class_name = ?", [*args, class_name]
        if name is not None:
            sql, args = sql + " AND name = ?", [*args, name]
        return [json.loads(r[0]) for r in conn.execute(sql + " ORDER BY id", args)]

    def update_object(self, space: str, version: str | int, key: str, /, **fields: Any) -> dict:
        """Change fields of one object record (``name=...``, ``remembered=True``, ...) in the
        index; the version folder's ``objects.json`` keeps the record as captured.

        Returns:
            The updated record.

        Raises:
            NotFound: no such space, version or object key.
            ConfigError: ``key`` was given as a field, or the result is not a valid record.
        """
        if "key" in fields:
            raise ConfigError("an object's key cannot be changed")
        conn = self._conn()
        with transaction(conn):
            srow = self._space_row(conn, space)
            vrow = self._version_row(conn, srow["id"], srow["name"], version)
            row = conn.execute(
                "SELECT id, data FROM objects WHERE version_id = ? AND key = ?",
                (vrow["id"], key),
            ).fetchone()
            if row is None:
                raise NotFound(f"{srow['name']}/{version_name(vrow['idx'])} has no object {key!r}")
            rec = check_object({**json.loads(row["data"]), **fields}, where=f"object {key!r}")
            _key, class_name, obj_name, n_voxels, data = row_values(rec)
            conn.execute(
                "UPDATE objects SET class_name = ?, name = ?, n_voxels = ?, data = ? WHERE id = ?",
                (class_name, obj_name, n_voxels, data, row["id"]),
            )
        return rec

    def recover(self) -> RecoveryReport:
        """Repair what crashed writers left behind; see :mod:`insitu.store` for the rules.

        Safe to call at any time, also while other stores work on the same directory.

        Returns:
            A :class:`~insitu.store.RecoveryReport` of what was changed.
        """
        return _recovery.recover(self)


MAX_VERSION_INDEX = 2**63 - 1
"""SQLite's largest integer: a larger version number cannot name any version."""


def _version_index(version: object) -> int:
    index: int | None = None
    if isinstance(version, str):
        digits = version[1:] if version[:1] == "v" else version
        if digits.isascii() and digits.isdigit():
            # Longer than any 64-bit number: too large (and int() refuses > 4300 digits).
            significant = digits.lstrip("0") or "0"
            index = int(significant) if len(significant) <= 20 else MAX_VERSION_INDEX + 1
    elif not isinstance(version, bool):
        with contextlib.suppress(TypeError):
            index = operator.index(version)  # int, numpy integers
    if index is None:
        hint = did_you_mean(version, ["latest"]) if isinstance(version, str) else ""
        raise ConfigError(f"a version is 'vNNN', a number or 'latest', got {_shown(version)}{hint}")
    if index < 0:
        raise ConfigError(f"version numbers start at 0, got {_shown(version)}")
    if index > MAX_VERSION_INDEX:
        raise ConfigError(f"version numbers go up to {MAX_VERSION_INDEX}, got {_shown(version)}")
    return index


def did_you_mean(wanted: str, known: list[str]) -> str:
    """``"; did you mean 'kitchen'?"`` for the known name closest to a mistyped one (letter
    case ignored), else ``""``."""
    lowered = {k.lower(): k for k in known}
    close = difflib.get_close_matches(str(wanted).lower()[:100], list(lowered), n=1, cutoff=0.6)
    return f"; did you mean {lowered[close[0]]!r}?" if close else ""


def _shown(value: object, limit: int = 40) -> str:
    """``repr(value)`` cut to ``limit`` characters (a client may send megabytes)."""
    text = (
        repr(value) if not isinstance(value, int) or value.bit_length() < 128 else "a huge number"
    )
    return text if len(text) <= limit else text[: limit - 3] + "..."
