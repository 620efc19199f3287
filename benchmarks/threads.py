"""Encoding under CPU contention: one process alone, then two at once, with and without the
thread budget (``insitu.threads``), on RedKitchen frames.

Each worker loads the encoder, encodes two frames to warm up, waits until every worker of
its run is ready, then encodes frames for at most ``--seconds`` and reports its median
ms/frame. Two configurations, measured in the same run:

- ``libraries' defaults`` (the peer; what insitu did before the budget): torch is imported
  before insitu, so its OpenMP pool keeps the machine's core count and spins when idle;
- ``insitu budget``: insitu imported first (one budget from the CPUs available, idle OpenMP
  threads sleep).

The slowdown is (median ms/frame with two processes) / (alone). Target: <= 2.5x with the
budget (it was 20x in the field on this 2-core machine). The load average is printed beside
each figure: the machine is shared, other load inflates both.

Usage: ``python benchmarks/threads.py [--encoder bridge:lite0] [--frames 12] [--seconds 40]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "7scenes-redkitchen"
MODES = {"defaults": "libraries' defaults", "budget": "insitu budget"}


def worker(args: argparse.Namespace) -> None:
    if args.worker == "defaults":
        import torch  # loaded before insitu: OpenMP keeps its own settings
    import numpy as np

    from insitu.capture import CaptureOptions, open_capture
    from insitu.models import load_encoder
    from insitu.threads import apply_thread_budget

    threads = apply_thread_budget() if args.worker == "budget" else None
    import torch

    enc = load_encoder(args.encoder, device="cpu")
    reader = open_capture(DATA, CaptureOptions(stride=5, max_frames=args.frames + 2))
    frames = [f.rgb for f in reader]
    for rgb in frames[:2]:
        enc.encode_image_dense(rgb)
    Path(f"{args.go}.ready.{os.getpid()}").touch()
    while not os.path.exists(args.go):
        time.sleep(0.01)
    times: list[float] = []
    start = time.perf_counter()
    for rgb in frames[2:]:
        t0 = time.perf_counter()
        enc.encode_image_dense(rgb)
        times.append(time.perf_counter() - t0)
        if time.perf_counter() - start > args.seconds and len(times) >= 3:
            break
    print(
        json.dumps(
            {
                "ms": 1000 * float(np.median(times)),
                "frames": len(times),
                "torch_threads": torch.get_num_threads(),
                "budget": threads,
            }
        )
    )


def run(mode: str, processes: int, args: argparse.Namespace, tmp: str) -> tuple[list[dict], float]:
    go = os.path.join(tmp, f"go-{mode}-{processes}")
    cmd = [sys.executable, __file__, "--worker", mode, "--go", go]
    cmd += ["--encoder", args.encoder, "--frames", str(args.frames), "--seconds", str(args.seconds)]
    env = os.environ | {"PYTHONPATH": str(ROOT / "src")}
    for var in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "INSITU_THREADS"):
        env.pop(var, None)  # each configuration chooses for itself
    procs = [
        subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True) for _ in range(processes)
    ]
    while len(list(Path(tmp).glob(f"go-{mode}-{processes}.ready.*"))) < processes:
        if any(p.poll() not in (None, 0) for p in procs):
            raise SystemExit(f"a {mode} worker failed")
        time.sleep(0.1)
    Path(go).touch()
    load = os.getloadavg()[0]
    results = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    return results, max(load, os.getloadavg()[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--encoder", default="bridge:lite0")
    ap.add_argument("--frames", type=int, default=12, help="frames each worker may encode")
    ap.add_argument("--seconds", type=float, default=40.0, help="time cap per worker")
    ap.add_argument("--worker", choices=sorted(MODES), help=argparse.SUPPRESS)
    ap.add_argument("--go", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return
    print(f"{args.encoder} on {DATA.name}, {os.cpu_count()} CPUs")
    pairs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode, label in MODES.items():
            (alone,), load1 = run(mode, 1, args, tmp)
            pair, load2 = run(mode, 2, args, tmp)
            both = sorted(r["ms"] for r in pair)
            slowdown = max(both) / alone["ms"]
            pairs[mode] = max(both)
            print(
                f"{label:<20} alone {alone['ms']:7.0f} ms/frame (load {load1:.2f}); two at once "
                f"{both[0]:7.0f} / {both[1]:7.0f} ms/frame (load {load2:.2f}); slowdown "
                f"{slowdown:5.1f}x; torch threads {alone['torch_threads']}"
                + (
                    ""
                    if mode == "defaults"
                    else f" (target <= 2.5x: {'met' if slowdown <= 2.5 else 'MISSED'})"
                )
            )

    print(
        f"two at once, slower of the pair: insitu budget {pairs['budget']:.0f} ms/frame, "
        f"libraries' defaults {pairs['defaults']:.0f} ms/frame "
        f"({pairs['defaults'] / pairs['budget']:.1f}x)"
    )


if __name__ == "__main__":
    main()
