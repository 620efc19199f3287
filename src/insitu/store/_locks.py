"""Advisory file locks that work across threads and processes, and owner tokens.

Locks are ``flock`` locks (``msvcrt.locking`` on Windows, untested). The operating system
drops them when their process dies, even by SIGKILL, which is what makes them usable as
"is the writer of this still alive?" markers: every open :class:`~insitu.store.Store` holds
an *owner lock* ``.insitu/owners/<token>.lock`` for its lifetime and puts its token into the
names of its staging folders and trash entries and into the jobs it runs. Recovery removes
what belongs to tokens whose lock nobody holds.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

from insitu.errors import InsituError

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None  # type: ignore[assignment]
    import msvcrt

LOCK_TIMEOUT_S = 60.0
"""How long to wait for a space lock before giving up (critical sections take milliseconds)."""

_thread_locks: dict[str, threading.Lock] = {}
_thread_locks_guard = threading.Lock()


def _try_lock(fd: int) -> bool:
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        else:
            os.lseek(fd, 0, os.SEEK_SET)
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
    except OSError:
        return False
    return True


def _unlock(fd: int) -> None:
    if fcntl is not None:
        fcntl.flock(fd, fcntl.LOCK_UN)
    else:
        os.lseek(fd, 0, os.SEEK_SET)
        msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)


@contextlib.contextmanager
def file_lock(path: Path, *, timeout_s: float = LOCK_TIMEOUT_S) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` (created if missing) against every other thread and
    process; raise :class:`InsituError` after ``timeout_s`` seconds of waiting."""
    key = str(path)
    with _thread_locks_guard:
        tlock = _thread_locks.setdefault(key, threading.Lock())
    if not tlock.acquire(timeout=timeout_s):
        raise InsituError(f"timed out after {timeout_s:.0f} s waiting for the lock {path}")
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            deadline = time.monotonic() + timeout_s
            delay = 0.001
            while not _try_lock(fd):
                if time.monotonic() > deadline:
                    raise InsituError(
                        f"timed out after {timeout_s:.0f} s waiting for the lock {path} "
                        "(held by another process)"
                    )
                time.sleep(delay)
                delay = min(delay * 2, 0.05)
            try:
                yield
            finally:
                _unlock(fd)
        finally:
            os.close(fd)
    finally:
        tlock.release()


class OwnerLock:
    """The liveness marker of one open store: a locked file ``<owners>/<token>.lock``."""

    def __init__(self, owners_dir: Path):
        owners_dir.mkdir(parents=True, exist_ok=True)
        while True:
            token = uuid.uuid4().hex
            path = owners_dir / f"{token}.lock"
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            # Recovery in another process may have taken and unlinked the file between our
            # create and our lock; then the lock guards nothing and we try a new token.
            if _try_lock(fd) and _same_file(fd, path):
                break
            os.close(fd)
        self.token = token
        self.path = path
        self._fd: int | None = fd

    def release(self) -> None:
        """Drop the lock and remove the file (idempotent)."""
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            self.path.unlink()
        os.close(self._fd)
        self._fd = None


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    fst = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (fst.st_dev, fst.st_ino)


def owner_alive(owners_dir: Path, token: str) -> bool:
    """Whether the store that holds ``token`` is still open (in any process)."""
    path = owners_dir / f"{token}.lock"
    try:
        fd = os.open(path, os.O_RDWR)
    except (FileNotFoundError, ValueError):
        return False
    try:
        if _try_lock(fd):
            _unlock(fd)
            return False
        return True
    finally:
        os.close(fd)


def reap_owners(owners_dir: Path, *, keep: str) -> list[str]:
    """Remove the lock files of dead owners; return their tokens."""
    dead = []
    for entry in os.scandir(owners_dir):
        token, ext = os.path.splitext(entry.name)
        if ext != ".lock" or token == keep:
            continue
        try:
            fd = os.open(entry.path, os.O_RDWR)
        except FileNotFoundError:
            continue
        try:
            if _try_lock(fd):
                # Unlink while holding the lock, so nobody can be mid-way through taking it.
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(entry.path)
                dead.append(token)
        finally:
            os.close(fd)
    return dead
