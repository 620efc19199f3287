"""Footprint helpers: the GPU libraries' code that a CUDA build of torch maps at import is
handed back in a process that cannot run it, and nothing it computes changes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2] / "src"

PROBE = """
import json, torch
from insitu.memory import GPU_LIBRARIES, release_gpu_library_code

def resident_gpu_code_kb():
    total, inside = 0, False
    for line in open("/proc/self/smaps"):
        head = line.split()
        if head and "-" in head[0] and len(head) >= 5:
            inside = len(head) >= 6 and head[1] == "r-xp" and bool(GPU_LIBRARIES.search(head[5]))
        elif inside and line.startswith("Rss:"):
            total += int(head[1])
    return total

x = torch.randn(96, 96, generator=torch.Generator().manual_seed(0))
conv = torch.nn.Conv2d(3, 8, 3)
image = torch.ones(1, 3, 16, 16)
reference = [(x @ x).sum().item(), conv(image).sum().item()]
cuda = torch.cuda.is_available()
before = resident_gpu_code_kb()
if {through_device}:
    from insitu.device import resolve_device
    resolve_device("cpu")
    released = release_gpu_library_code()  # the call resolve_device made, cached
else:
    released = release_gpu_library_code()
after = resident_gpu_code_kb()
print(json.dumps({{
    "before_kb": before, "after_kb": after, "released": released, "cuda": cuda,
    "again": release_gpu_library_code(), "cuda_after": torch.cuda.is_available(),
    "same": [(x @ x).sum().item(), conv(image).sum().item()] == reference,
}}))
"""


def _probe(through_device: bool) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(through_device=through_device)],
        capture_output=True, text=True, timeout=120,
        env=os.environ | {"PYTHONPATH": str(SRC)},
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not os.path.exists("/proc/self/smaps"), reason="needs Linux /proc")
def test_gpu_library_code_is_handed_back_and_torch_computes_the_same():
    r = _probe(through_device=False)
    if r["before_kb"] == 0:
        pytest.skip("this torch build maps no GPU libraries")
    assert r["before_kb"] > 10_000  # what the pinned CUDA build leaves resident at import
    assert r["released"] > 0 and r["again"] == r["released"]  # once per process
    assert r["after_kb"] < r["before_kb"] / 10
    assert r["same"] and r["cuda_after"] == r["cuda"]


@pytest.mark.skipif(not os.path.exists("/proc/self/smaps"), reason="needs Linux /proc")
def test_choosing_a_device_without_cuda_hands_the_gpu_code_back():
    r = _probe(through_device=True)
    if r["cuda"] or r["before_kb"] == 0:
        pytest.skip("CUDA is usable here, or this torch build maps no GPU libraries")
    assert r["released"] > 0 and r["after_kb"] < r["before_kb"] / 10 and r["same"]
