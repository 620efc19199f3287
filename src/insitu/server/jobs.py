"""Background jobs: processing uploads and training, in a thread pool of the server process.

The job's record in the store is the only truth (state, progress, stage, error, result):
clients poll it or follow it by Server-Sent Events, and a restarted server sees what the
store's recovery made of it (jobs of a killed server become ``failed``). Work reports progress
through :meth:`JobRunner.reporter`; cancelling a job sets its state in the store, and the next
progress report of the worker then gets :class:`~insitu.errors.Conflict` and stops the work
(between frames while fusing).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from insitu.errors import Conflict, InsituError, NotFound
from insitu.server.errors import Unavailable, without_server_paths
from insitu.store import Job, Store
from insitu.threads import own_torch_threads

log = logging.getLogger("insitu.server")

Work = Callable[["Reporter"], dict[str, Any]]
"""``work(report) -> result``: the job's body; ``report(fraction, stage)`` as it goes."""


class Cancelled(Exception):
    """Raised inside a worker whose job was cancelled (or whose server is stopping)."""


class Reporter:
    """Progress of one job into the store: ``report(fraction, stage)``; raises
    :class:`Cancelled` once the job was cancelled. Reports closer than ``min_interval_s``
    with the same stage are skipped (SQLite writes are not free)."""

    def __init__(self, runner: JobRunner, job_id: str, *, min_interval_s: float = 0.1) -> None:
        self.runner, self.job_id, self.min_interval_s = runner, job_id, min_interval_s
        self._last = (0.0, "")

    def __call__(self, fraction: float, stage: str) -> None:
        if self.runner.stopping.is_set():
            raise Cancelled("the server is stopping")
        now = time.monotonic()
        if stage == self._last[1] and now - self._last[0] < self.min_interval_s:
            return
        self._last = (now, stage)
        try:
            self.runner.store.update_job(
                self.job_id, progress=min(max(float(fraction), 0.0), 1.0), stage=stage
            )
        except Conflict:
            raise Cancelled(f"job {self.job_id} was cancelled") from None


class JobRunner:
    """A pool of ``workers`` threads running jobs recorded in ``store``."""

    def __init__(self, store: Store, *, workers: int = 1) -> None:
        self.store = store
        self.stopping = threading.Event()
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="insitu-job")
        self._futures: dict[str, tuple[Future, Callable[[], None] | None]] = {}
        self._lock = threading.Lock()

    def submit(
        self,
        kind: str,
        space: str | None,
        work: Work,
        *,
        params: dict[str, Any] | None = None,
        cleanup: Callable[[], None] | None = None,
        on_cancelled: Callable[[dict[str, Any]], None] | None = None,
    ) -> Job:
        """Record a queued job and start ``work`` when a worker is free.

        Args:
            cleanup: runs after the job ends, whatever the outcome (removes uploads).
            on_cancelled: runs with the result of work that finished although the job was
                cancelled meanwhile (to undo what it made, e.g. delete the new version).
        """
        if self.stopping.is_set():
            raise Unavailable("the server is shutting down; no new jobs")
        job = self.store.create_job(kind, space, params=params)
        future = self._pool.submit(self._run, job.id, work, cleanup, on_cancelled)
        with self._lock:
            self._futures[job.id] = (future, cleanup)
        future.add_done_callback(lambda _f, jid=job.id: self._forget(jid))
        return job

    def _forget(self, job_id: str) -> None:
        with self._lock:
            self._futures.pop(job_id, None)

    def active(self) -> int:
        with self._lock:
            return len(self._futures)

    def _run(self, job_id: str, work: Work, cleanup, on_cancelled) -> None:
        own_torch_threads()  # the full budget, whatever a search's text embedding set
        try:
            self._execute(job_id, work, on_cancelled)
        finally:
            _cleanup(job_id, cleanup)

    def _execute(self, job_id: str, work: Work, on_cancelled) -> None:
        store = self.store
        try:
            store.update_job(job_id, state="running", progress=0.0, stage="starting")
        except (Conflict, NotFound):
            return  # cancelled while queued, or its space was deleted
        try:
            result = work(Reporter(self, job_id))
        except Cancelled as exc:
            self._finish(job_id, state="failed", error=str(exc), stopping=True)
            return
        except InsituError as exc:
            self._finish(job_id, state="failed", error=str(exc))
            return
        except Exception as exc:
            log.exception("job %s failed", job_id)
            self._finish(job_id, state="failed", error=f"internal error: {type(exc).__name__}")
            return
        try:
            store.update_job(job_id, state="done", stage="done", result=result)
        except Conflict:  # cancelled after the last progress report
            if on_cancelled is not None:
                try:
                    on_cancelled(result)
                except Exception:
                    log.exception("job %s: undoing the work of a cancelled job failed", job_id)
        except NotFound:
            pass

    def _finish(self, job_id: str, *, state: str, error: str, stopping: bool = False) -> None:
        if stopping and not self.stopping.is_set():
            return  # a user cancel: the job is already in state cancelled
        error = without_server_paths(error, self.store.data_dir)
        with contextlib.suppress(Conflict, NotFound):
            self.store.update_job(job_id, state=state, error=error)

    def cancel(self, job_id: str) -> Job:
        """Mark a job cancelled; a queued one never starts, a running one stops at its next
        progress report. Raises Conflict if it has already finished."""
        job = self.store.update_job(job_id, state="cancelled", error="cancelled by the user")
        with self._lock:
            entry = self._futures.get(job_id)
        if entry is not None and entry[0].cancel():
            _cleanup(job_id, entry[1])  # it never started, so _run will not clean up
        return job

    def shutdown(self, *, timeout_s: float = 30.0) -> None:
        """Stop: queued jobs fail ("server stopped"), running ones stop at their next report."""
        self.stopping.set()
        with self._lock:
            pending = dict(self._futures)
        for job_id, (future, cleanup) in pending.items():
            if future.cancel():
                with contextlib.suppress(Conflict, NotFound):
                    self.store.update_job(
                        job_id, state="failed", error="server stopped before the job started"
                    )
                _cleanup(job_id, cleanup)
        deadline = time.monotonic() + timeout_s
        for future, _ in pending.values():
            with contextlib.suppress(Exception):
                future.result(timeout=max(0.0, deadline - time.monotonic()))
        self._pool.shutdown(wait=False, cancel_futures=True)


def _cleanup(job_id: str, cleanup: Callable[[], None] | None) -> None:
    if cleanup is None:
        return
    try:
        cleanup()
    except Exception:
        log.exception("job %s: cleanup failed", job_id)
