"""Helpers for the store tests: object records, small versions, child interpreters."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np

from insitu.store import Store


def make_objects(n: int, *, offset: float = 0.0) -> list[dict]:
    """``n`` object records with numpy fields, as the scene stage would hand them over."""
    return [
        {
            "key": f"obj{i:03d}",
            "class_name": "chair" if i % 2 == 0 else "table",
            "n_voxels": np.int64(10 + i),
            "centroid": np.array([i, 0.5, offset], dtype=np.float32),
            "bbox_min": [i - 0.5, 0.0, offset - 0.5],
            "bbox_max": [i + 0.5, 1.0, offset + 0.5],
            "colour": [200, 100, 50],
        }
        for i in range(n)
    ]


def write_version(store: Store, space: str, *, capture_name: str = "", n_objects: int = 2):
    """Store a small version: a memory-mappable array, a mesh stand-in, a manifest, objects."""
    with store.new_version(space, capture_name=capture_name) as draft:
        np.save(draft.path / "vertex_features.npy", np.full((4, 3), len(capture_name), np.float16))
        (draft.path / "mesh.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nend_header\n")
        draft.manifest = {
            "encoder": "fake",
            "vocabulary": ["chair", "table"],
            "voxel_size_m": np.float32(0.04),
            "n_frames": 12,
            "timings_s": {"fusion": 1.5},
        }
        draft.objects = make_objects(n_objects)
    assert draft.version is not None
    return draft.version


def run_child(
    code: str, *args: str, timeout_s: float = 30, ok: bool = True
) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter (``sys.argv[1:] == args``); with ``ok``, expect
    it to succeed."""
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    if ok:
        assert proc.returncode == 0, proc.stderr
    return proc


def spawn_child(code: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
