"""The thread budget: chosen from the CPUs the process may use, overridable, applied to
torch, numba and BLAS alike, with idle OpenMP threads that sleep."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from insitu import threads
from insitu.errors import ConfigError

SRC = Path(__file__).resolve().parents[2] / "src"


def _write(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


@pytest.mark.parametrize(
    ("files", "cpus"),
    [
        ({"cpu.max": "150000 100000\n"}, 1.5),  # cgroup v2 quota
        ({"cpu.max": "max 100000\n"}, None),  # v2, no quota
        ({"cpu/cpu.cfs_quota_us": "50000\n", "cpu/cpu.cfs_period_us": "100000\n"}, 0.5),  # v1
        ({"cpu/cpu.cfs_quota_us": "-1\n", "cpu/cpu.cfs_period_us": "100000\n"}, None),
        ({"cpu.max": "garbage"}, None),
        ({}, None),
    ],
)
def test_cgroup_quota(tmp_path, files, cpus):
    assert threads.cgroup_cpu_limit(_write(tmp_path, files)) == cpus


def test_available_cpus_is_the_affinity_capped_by_the_quota(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    monkeypatch.setattr(threads, "cgroup_cpu_limit", lambda: None)
    assert threads.available_cpus() == 4
    monkeypatch.setattr(threads, "cgroup_cpu_limit", lambda: 1.5)
    assert threads.available_cpus() == 2  # a partial CPU still gets a thread
    monkeypatch.setattr(threads, "cgroup_cpu_limit", lambda: 0.2)
    assert threads.available_cpus() == 1


def test_budget_overrides(monkeypatch):
    monkeypatch.setattr(threads, "available_cpus", lambda: 3)
    monkeypatch.delenv("INSITU_THREADS", raising=False)
    assert threads.thread_budget() == 3
    monkeypatch.setenv("INSITU_THREADS", "5")
    assert threads.thread_budget() == 5
    assert threads.thread_budget(2) == 2  # the flag wins over the variable
    monkeypatch.setenv("INSITU_THREADS", "many")
    with pytest.raises(
        ConfigError, match=r"\$INSITU_THREADS must be a positive integer, got 'many'"
    ):
        threads.thread_budget()
    with pytest.raises(ConfigError, match="threads must be >= 1, got 0"):
        threads.thread_budget(0)


PROBE = """
import json, os, sys
{before}
import numpy as np, numba, torch
from threadpoolctl import threadpool_info
numba.njit(parallel=True)(lambda a: a.sum())(np.ones(100))  # launches numba's pool
print(json.dumps({{
    "torch": torch.get_num_threads(),
    "numba": numba.get_num_threads(),
    "blas": sorted({{i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}}),
    "wait_policy": os.environ.get("OMP_WAIT_POLICY"),
}}))
"""


def _probe(before: str, **env: str) -> dict:
    full = {k: v for k, v in os.environ.items() if k not in threads.COUNT_VARS}
    full.pop("OMP_WAIT_POLICY", None)
    full |= {"PYTHONPATH": str(SRC)} | env
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(before=before)],
        capture_output=True,
        text=True,
        env=full,
        check=True,
        timeout=120,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_import_insitu_sets_one_budget_before_the_libraries_load():
    got = _probe("import insitu", INSITU_THREADS="1")
    assert got == {"torch": 1, "numba": 1, "blas": [1], "wait_policy": "PASSIVE"}


def test_the_users_wait_policy_is_kept():
    assert _probe("import insitu", OMP_WAIT_POLICY="ACTIVE")["wait_policy"] == "ACTIVE"


def test_the_cli_flag_applies_to_libraries_loaded_before_and_after(tmp_path):
    """``insitu --threads 1``: numpy's BLAS was loaded by the parser, torch and numba load in
    the command; all end at the budget."""
    cli = f"from insitu.cli import main; assert main(['--threads', '1', 'spaces', '--data', {str(tmp_path)!r}]) == 0"
    got = _probe(cli)
    assert (got["torch"], got["numba"], got["blas"]) == (1, 1, [1])


def test_apply_resizes_pools_already_loaded():
    got = _probe("import torch, numba, numpy; import insitu.threads as t; t.apply_thread_budget(1)")
    assert (got["torch"], got["numba"], got["blas"]) == (1, 1, [1])


def test_single_thread_torch_is_scoped_to_the_calling_thread():
    # A search's text embedding runs on one thread; a processing job's thread beside it,
    # and the calling thread afterwards, keep their pool.
    import threading

    import torch

    from insitu.threads import own_torch_threads, single_thread_torch

    threads.apply_thread_budget(2)
    inside, other = [], []
    entered, release = threading.Event(), threading.Event()

    def search():
        with single_thread_torch():
            inside.append(torch.get_num_threads())
            entered.set()
            release.wait(5)

    def job():
        entered.wait(5)
        own_torch_threads()  # what a server's job worker does first
        other.append(torch.get_num_threads())
        release.set()

    workers = [threading.Thread(target=search), threading.Thread(target=job)]
    for t in workers:
        t.start()
    for t in workers:
        t.join()
    assert inside == [1]
    assert other == [2]
    assert torch.get_num_threads() == 2


ARENA_PROBE = """
import ctypes, re, sys, tempfile, threading
{before}
def churn():  # enough live blocks at once that each thread takes an arena if it may
    blocks = [bytearray(4096) for _ in range(2000)]
    barrier.wait()
    del blocks
barrier = threading.Barrier(8)
workers = [threading.Thread(target=churn) for _ in range(8)]
for w in workers: w.start()
for w in workers: w.join()
libc = ctypes.CDLL(None)
libc.fopen.restype = ctypes.c_void_p
libc.fopen.argtypes = [ctypes.c_char_p, ctypes.c_char_p]
libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
libc.fclose.argtypes = [ctypes.c_void_p]
with tempfile.NamedTemporaryFile(suffix=".xml") as f:
    fp = libc.fopen(f.name.encode(), b"w")
    libc.malloc_info(0, fp)
    libc.fclose(fp)
    print(len(re.findall(r'<heap nr="', open(f.name).read())))
"""


def _arenas(before: str, **env: str) -> int:
    full = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"}
    full |= {"PYTHONPATH": str(SRC)} | env
    out = subprocess.run(
        [sys.executable, "-c", ARENA_PROBE.format(before=before)],
        capture_output=True, text=True, env=full, check=True, timeout=120,
    ).stdout  # fmt: skip
    return int(out.strip().splitlines()[-1])


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or not os.confstr("CS_GNU_LIBC_VERSION"),
    reason="malloc arenas are glibc's",
)
def test_import_insitu_keeps_one_malloc_arena_per_thread_of_the_budget():
    """Eight threads allocating at once get arenas of their own (the freed pages of each
    stay resident); after ``import insitu`` with a budget of two they share two."""
    assert _arenas("", INSITU_THREADS="2") > 2
    assert _arenas("import insitu", INSITU_THREADS="2") <= 2
    assert _arenas("import insitu", INSITU_THREADS="2", MALLOC_ARENA_MAX="4") > 2
