"""A small synthetic capture, its class list, the options both backends run with."""

from __future__ import annotations

from pathlib import Path

import pytest
from execution_helpers import N_FRAMES

from insitu.fusion import FusionConfig
from insitu.spaces import ProcessOptions
from insitu.synth import CLASS_NAMES, make_room, write_capture


@pytest.fixture(scope="session")
def capture(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("execution")
    return write_capture(
        make_room(4, n_objects=6), root / "cap", n_frames=N_FRAMES, width=160, height=120, seed=4
    )


@pytest.fixture(scope="session")
def vocabulary_file(capture) -> Path:
    path = capture.parent / "classes.txt"
    path.write_text(
        "\n".join(
            n + (" [stuff]" if n in ("floor", "wall", "ceiling") else "") for n in CLASS_NAMES
        )
    )
    return path


@pytest.fixture(scope="session")
def options(vocabulary_file) -> ProcessOptions:
    """bridge:lite0: a real encoder whose weights ship in a PyPI package (workers load it)."""
    return ProcessOptions(
        encoder="bridge:lite0",
        fusion=FusionConfig(voxel_size_m=0.05),
        vocabulary_file=str(vocabulary_file),
        device="cpu",
    )
