"""One CPU thread budget per process for torch, numba and BLAS, from the CPUs this process
may actually use.

Left alone, each library sizes its own pool from the machine's cores (torch's OpenMP, numba's,
OpenBLAS, MKL) and libgomp's idle threads spin for a while after each parallel region. Two
such processes on one machine then fight for every core: bridge encoding on this 2-core
machine fell from about 3 to 0.2 frames/s with a second encoding process beside it
(``benchmarks/threads.py``). So insitu:

- sizes every pool to one budget: ``--threads N`` (the CLI) or ``$INSITU_THREADS``, else the
  CPUs available to the process: its CPU affinity (``os.sched_getaffinity``), capped by a
  cgroup CPU quota (``cpu.max`` in cgroup v2, ``cpu.cfs_quota_us`` in v1; containers, CI);
- makes idle OpenMP threads sleep instead of spin (``OMP_WAIT_POLICY=PASSIVE``).

OpenMP reads its environment once, when the library loads, which is why ``import insitu``
sets these variables (only those the user has not set) before torch or numba can load; a
script that imports torch first keeps torch's spinning pool (set ``OMP_WAIT_POLICY=PASSIVE``
yourself then). :func:`apply_thread_budget` also resizes the pools of libraries already loaded.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from insitu.errors import ConfigError

THREADS_ENV = "INSITU_THREADS"
"""Overrides the budget (a positive integer)."""
COUNT_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")
"""What OpenMP (torch), MKL, OpenBLAS and numba read when they load."""
CGROUP_ROOT = Path("/sys/fs/cgroup")


def cgroup_cpu_limit(root: Path = CGROUP_ROOT) -> float | None:
    """CPUs the process's cgroup quota allows (e.g. 1.5), or None when there is no quota."""
    candidates = [(root / "cpu.max", None)]  # cgroup v2: "QUOTA PERIOD" or "max PERIOD"
    candidates.append((root / "cpu" / "cpu.cfs_quota_us", root / "cpu" / "cpu.cfs_period_us"))
    candidates.append((root / "cpu.cfs_quota_us", root / "cpu.cfs_period_us"))  # v1, flat
    for quota_file, period_file in candidates:
        try:
            if period_file is None:
                quota, period = quota_file.read_text().split()[:2]
            else:
                quota, period = quota_file.read_text().strip(), period_file.read_text().strip()
        except (OSError, ValueError):
            continue
        if quota in ("max", "-1"):
            return None
        try:
            q, p = int(quota), int(period)
        except ValueError:
            continue
        if q > 0 and p > 0:
            return q / p
    return None


def available_cpus() -> int:
    """CPUs this process may run on: its affinity mask, capped by a cgroup quota (>= 1)."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        n = os.cpu_count() or 1
    quota = cgroup_cpu_limit()
    if quota is not None:
        n = min(n, math.ceil(quota))
    return max(1, n)


def thread_budget(threads: int | None = None) -> int:
    """``threads`` when given, else ``$INSITU_THREADS``, else :func:`available_cpus`.

    Raises:
        ConfigError: the count, or the variable, is not a positive integer.
    """
    if threads is None:
        env = os.environ.get(THREADS_ENV, "").strip()
        if not env:
            return available_cpus()
        try:
            threads = int(env)
        except ValueError:
            raise ConfigError(f"${THREADS_ENV} must be a positive integer, got {env!r}") from None
        source = f"${THREADS_ENV}"
    else:
        source = "threads"
    if threads < 1:
        raise ConfigError(f"{source} must be >= 1, got {threads}")
    return int(threads)


def current_budget() -> int:
    """The thread budget in force: the one :func:`apply_thread_budget` last applied, else
    :func:`thread_budget` (for pools sized per call, such as scipy's KD-tree queries)."""
    return _APPLIED if _APPLIED is not None else thread_budget()


def set_thread_environment(threads: int, *, override: bool) -> None:
    """The variables OpenMP, MKL, OpenBLAS and numba read when they load. ``override``
    False keeps what the user set; the wait policy is never overridden."""
    for var in COUNT_VARS:
        if var == "NUMBA_NUM_THREADS" and "numba" in sys.modules:
            continue  # numba re-reads it at each compile and refuses a change once launched
        if override or var not in os.environ:
            os.environ[var] = str(threads)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


_APPLIED: int | None = None
"""The budget :func:`apply_thread_budget` last applied."""


def apply_thread_budget(threads: int | None = None) -> int:
    """Size torch's, numba's and the BLAS pools to :func:`thread_budget` (``threads``), for the
    libraries already loaded and, through the environment, for those that load later.

    Returns the budget.
    """
    global _APPLIED
    n = thread_budget(threads)
    _APPLIED = n
    set_thread_environment(n, override=True)
    # numba first: launching its OpenMP pool resets the OpenMP thread count torch uses to
    # numba's own (NUMBA_NUM_THREADS, set above for pools that launch later).
    if "numba" in sys.modules:
        import numba

        numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)
    if "numpy" in sys.modules:  # its BLAS is loaded with it
        from threadpoolctl import threadpool_limits

        threadpool_limits(n, user_api="blas")
    return n


def default_thread_environment() -> None:
    """At ``import insitu``: the budget for libraries not loaded yet, unless the user chose,
    and as many malloc arenas (:func:`insitu.memory.limit_malloc_arenas`).

    A bad ``$INSITU_THREADS`` is left for :func:`thread_budget` to report where it is used.
    """
    try:
        n = thread_budget()
    except ConfigError:
        return
    set_thread_environment(n, override=THREADS_ENV in os.environ)
    # One malloc arena per thread of the budget, before the libraries start their threads.
    from insitu.memory import limit_malloc_arenas

    limit_malloc_arenas(n)


@contextmanager
def single_thread_torch() -> Iterator[None]:
    """Torch ops of the calling thread on one CPU thread, for work too small to split: a
    search text's embedding is a few 8 x 384 matrix products, whose OpenMP barrier waits for
    every thread of the pool, so on a busy machine a descheduled thread multiplies its
    latency (measured: 52 ms on two threads, 13 ms on one, at load 4.9). OpenMP thread
    counts are per thread, so other threads (a processing job beside a server's searches)
    keep theirs. A thread whose very first torch op falls within the window starts with one
    thread (torch sizes a thread's pool from the last count set): long-lived workers call
    :func:`own_torch_threads` first."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def own_torch_threads() -> None:
    """Give the calling thread the process's torch thread budget (a worker thread that does
    heavy work, e.g. a server's processing job, whatever the searches beside it set)."""
    import torch

    torch.set_num_threads(_APPLIED or thread_budget())
