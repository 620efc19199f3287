"""Fixtures shared by the synth tests: one small room and one tiny capture of it."""

from __future__ import annotations

import pytest

from insitu.synth import Room, make_room, write_capture

CAPTURE_KW = {"n_frames": 4, "width": 64, "height": 48, "seed": 3}


@pytest.fixture(scope="session")
def capture_kw() -> dict:
    """The arguments the ``capture`` fixture was written with."""
    return dict(CAPTURE_KW)


@pytest.fixture(scope="session")
def room() -> Room:
    return make_room(5, n_objects=10)


@pytest.fixture(scope="session")
def capture(room, tmp_path_factory):
    return write_capture(room, tmp_path_factory.mktemp("synth") / "day1", **CAPTURE_KW)
