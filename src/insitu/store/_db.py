"""The SQLite index: schema, connections, transactions. JSON is stored as TEXT, never pickled."""

from __future__ import annotations

import contextlib
import sqlite3
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

from insitu.errors import ConfigError

SCHEMA_VERSION = 1
BUSY_TIMEOUT_S = 30.0

SCHEMA = """
CREATE TABLE IF NOT EXISTS spaces (
    id          INTEGER PRIMARY KEY,
    name        TEXT NOT NULL UNIQUE COLLATE NOCASE,
    description TEXT NOT NULL DEFAULT '',
    created     TEXT NOT NULL,              -- ISO 8601, UTC
    next_index  INTEGER NOT NULL DEFAULT 0  -- version numbers are never reused
);
CREATE TABLE IF NOT EXISTS versions (
    id           INTEGER PRIMARY KEY,
    space_id     INTEGER NOT NULL REFERENCES spaces(id) ON DELETE CASCADE,
    idx          INTEGER NOT NULL,
    capture_name TEXT NOT NULL DEFAULT '',
    manifest     TEXT NOT NULL,             -- JSON, the same as the folder's manifest.json
    created      TEXT NOT NULL,
    UNIQUE (space_id, idx)
);
CREATE TABLE IF NOT EXISTS objects (
    id         INTEGER PRIMARY KEY,
    version_id INTEGER NOT NULL REFERENCES versions(id) ON DELETE CASCADE,
    key        TEXT NOT NULL,
    class_name TEXT NOT NULL,
    name       TEXT,
    n_voxels   INTEGER NOT NULL,
    data       TEXT NOT NULL,               -- JSON, the whole record
    UNIQUE (version_id, key)
);
CREATE INDEX IF NOT EXISTS objects_by_class ON objects (version_id, class_name);
CREATE TABLE IF NOT EXISTS labels (
    id         INTEGER PRIMARY KEY AUTOINCREMENT,
    space_id   INTEGER NOT NULL REFERENCES spaces(id) ON DELETE CASCADE,
    version_id INTEGER REFERENCES versions(id) ON DELETE CASCADE,  -- NULL: the whole space
    action     TEXT NOT NULL,
    payload    TEXT NOT NULL,               -- JSON
    created    TEXT NOT NULL,
    undone     TEXT                         -- NULL while in effect
);
CREATE INDEX IF NOT EXISTS labels_by_space ON labels (space_id, version_id);
CREATE TABLE IF NOT EXISTS jobs (
    id       TEXT PRIMARY KEY,
    kind     TEXT NOT NULL,
    space_id INTEGER REFERENCES spaces(id) ON DELETE CASCADE,  -- NULL: not tied to a space
    state    TEXT NOT NULL
             CHECK (state IN ('queued', 'running', 'done', 'failed', 'cancelled')),
    progress REAL NOT NULL DEFAULT 0,
    stage    TEXT NOT NULL DEFAULT '',
    error    TEXT,
    params   TEXT NOT NULL,                 -- JSON
    result   TEXT,                          -- JSON
    owner    TEXT,                          -- token of the store that runs it
    created  TEXT NOT NULL,
    updated  TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state);
"""


def now() -> str:
    """The current time as stored: ISO 8601 in UTC, milliseconds."""
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def parse_time(text: str | None) -> datetime | None:
    return None if text is None else datetime.fromisoformat(text)


def connect(path: Path) -> sqlite3.Connection:
    """A connection in autocommit mode (transactions via :func:`transaction`), WAL journal,
    foreign keys on, waiting up to ``BUSY_TIMEOUT_S`` for other writers."""
    conn = sqlite3.connect(
        path, timeout=BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False
    )
    conn.row_factory = sqlite3.Row
    conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
    conn.execute("PRAGMA foreign_keys = ON")
    # FULL: a commit survives power loss too, not only a killed process; writes are rare.
    conn.execute("PRAGMA synchronous = FULL")
    return conn


def initialise(conn: sqlite3.Connection, path: Path) -> None:
    """Create or check the schema (once per data directory, safe against concurrent opens)."""
    mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
    if str(mode).lower() != "wal":
        raise ConfigError(f"{path}: SQLite cannot use WAL journaling here (got {mode!r})")
    with transaction(conn):
        found = conn.execute("PRAGMA user_version").fetchone()[0]
        if found > SCHEMA_VERSION:
            raise ConfigError(
                f"{path} was written by a newer insitu (schema {found}, this one reads "
                f"{SCHEMA_VERSION}); upgrade insitu"
            )
        if found < SCHEMA_VERSION:
            for statement in SCHEMA.split(";"):
                if statement.strip():
                    conn.execute(statement)
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")


@contextlib.contextmanager
def transaction(conn: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (``ROLLBACK`` on any exception)."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        yield conn
        conn.execute("COMMIT")
    except BaseException:
        if conn.in_transaction:
            with contextlib.suppress(sqlite3.Error):
                conn.execute("ROLLBACK")
        raise
