"""Command-line start-up: how long ``insitu --help`` and an argument error take, each in a
fresh process, against the imports the CLI used to pay before answering (torch + trimesh)
and a bare interpreter, measured in the same run.

Target: ``insitu --help`` and argument errors <= 0.5 s.
Usage: ``python benchmarks/cli_startup.py [--repeat 7]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
CLI = "import sys; from insitu.cli import main; sys.exit(main())"
CASES = {
    "insitu --help": [CLI, "--help"],
    "insitu process --help": [CLI, "process", "--help"],
    "insitu process (argument error)": [CLI, "process"],
    "insitu spaces": [CLI, "spaces", "--data", "{tmp}"],
    "peer: import torch, trimesh": ["import torch, trimesh"],
    "peer: bare python": ["pass"],
}


def wall_s(argv: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", *argv], env=env, capture_output=True, check=False)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    import tempfile

    env = os.environ | {"PYTHONPATH": str(SRC)}
    with tempfile.TemporaryDirectory() as tmp:
        results = {}
        for name, argv in CASES.items():
            argv = [a.format(tmp=tmp) for a in argv]
            wall_s(argv, env)  # warm the file cache
            times = [wall_s(argv, env) for _ in range(args.repeat)]
            results[name] = (statistics.median(times), min(times), os.getloadavg()[0])
    help_s = results["insitu --help"][0]
    for name, (med, best, load) in results.items():
        print(f"{name:<34} median {med:6.3f} s  best {best:6.3f} s  (load {load:.2f})")
    print(
        f"insitu --help: {help_s:.3f} s (target <= 0.5 s: {'met' if help_s <= 0.5 else 'MISSED'});"
        f" {results['peer: import torch, trimesh'][0] / help_s:.1f}x faster than importing "
        "torch + trimesh"
    )


if __name__ == "__main__":
    main()
