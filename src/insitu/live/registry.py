"""The live sessions of one server: at most one per space, found by space or resumed by id,
closed into a version when their client has been gone for ``resume_s``."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from insitu.errors import Conflict, NotFound
from insitu.live.session import LiveSession

log = logging.getLogger("insitu.live")


class LiveSessions:
    """Sessions by space (lower-case name).

    Args:
        on_abandoned: called with a session whose client has not come back in time (the
            server closes it into a version); runs on the reaper thread.
    """

    def __init__(self, on_abandoned: Callable[[LiveSession], None], *, check_s: float = 5.0):
        self._sessions: dict[str, LiveSession] = {}
        self._lock = threading.Lock()
        self._on_abandoned = on_abandoned
        self._stop = threading.Event()
        self._reaper = threading.Thread(
            target=self._reap, args=(check_s,), name="live-reaper", daemon=True
        )
        self._reaper.start()

    def add(self, session: LiveSession) -> None:
        key = session.space.lower()
        with self._lock:
            other = self._sessions.get(key)
            if other is not None and not other.closed:
                raise Conflict(
                    f"space {session.space!r} already has a live session ({other.id}): resume "
                    "it with its id, or close it first"
                )
            self._sessions[key] = session

    def get(self, space: str) -> LiveSession:
        with self._lock:
            session = self._sessions.get(space.lower())
        if session is None or session.closed:
            raise NotFound(f"space {space!r} has no live session")
        return session

    def list(self) -> list[LiveSession]:
        with self._lock:
            return [s for s in self._sessions.values() if not s.closed]

    def resume(self, space: str, session_id: str) -> LiveSession:
        session = self.get(space)
        if session.id != session_id:
            raise NotFound(f"space {space!r} has no live session {session_id!r}")
        return session

    def remove(self, session: LiveSession) -> None:
        with self._lock:
            if self._sessions.get(session.space.lower()) is session:
                del self._sessions[session.space.lower()]

    def _reap(self, check_s: float) -> None:
        while not self._stop.wait(check_s):
            now = time.monotonic()
            with self._lock:
                gone = [
                    s
                    for s in self._sessions.values()
                    if s.detached_at is not None and now - s.detached_at > s.config.resume_s
                ]
            for session in gone:
                self.remove(session)
                try:
                    self._on_abandoned(session)
                except Exception:
                    log.exception("live %s: closing the abandoned session failed", session.id)

    def close_all(self) -> list[LiveSession]:
        """Stop the reaper; returns the sessions still open (the caller ends them)."""
        self._stop.set()
        with self._lock:
            sessions, self._sessions = list(self._sessions.values()), {}
        return [s for s in sessions if not s.closed]
