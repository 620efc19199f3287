"""The command line answers --help and argument errors without loading the heavy stages."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2] / "src"
HEAVY = ("torch", "trimesh", "numba", "scipy", "open3d")

# Parse the given arguments the way the console script does, then report which heavy
# modules ended up imported (argparse exits on --help and on errors, so report at exit).
PROBE = """
import atexit, json, sys
atexit.register(lambda: print(json.dumps(sorted(m for m in {heavy} if m in sys.modules)),
                              file=sys.__stderr__))
from insitu.cli import main
sys.exit(main({argv}))
"""


def _heavy_imports(argv: list[str]) -> tuple[int, list[str], str]:
    code = PROBE.format(heavy=HEAVY, argv=argv)
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60
    )
    *messages, loaded = proc.stderr.strip().splitlines()
    return proc.returncode, json.loads(loaded), proc.stdout + "\n".join(messages)


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["process", "--help"],
        ["query", "--help"],
        ["serve", "--help"],
        ["learn", "--help"],
        ["export", "--help"],
        ["stream", "--help"],
    ],
)
def test_help_loads_no_heavy_module(argv):
    rc, loaded, out = _heavy_imports(argv)
    assert rc == 0 and "usage: insitu" in out
    assert loaded == [], f"insitu {' '.join(argv)} imported {loaded}"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["process"], "the following arguments are required"),
        (["query", "kitchen"], "the following arguments are required: text"),
        (["fuse", "x", "--voxel", "big"], "invalid float value: 'big'"),
        (["nosuchcommand"], "invalid choice"),
    ],
)
def test_argument_errors_load_no_heavy_module(argv, message):
    rc, loaded, out = _heavy_imports(argv)
    assert rc == 2 and message in out
    assert loaded == [], f"insitu {' '.join(argv)} imported {loaded}"


def test_import_of_the_cli_loads_no_heavy_module():
    code = f"import sys, insitu.cli; print([m for m in {HEAVY} if m in sys.modules])"
    env = os.environ | {"PYTHONPATH": str(SRC)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    ).stdout
    assert out.strip() == "[]"


def test_version_flag():
    import insitu

    rc, loaded, out = _heavy_imports(["--version"])
    assert (rc, out.strip(), loaded) == (0, f"insitu {insitu.__version__}", [])
