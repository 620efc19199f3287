"""Fixtures of the server tests: tiny synthetic captures (day 1 and day 2 of one room), the
oracle encoder, a data directory with both processed (built once per session and copied for
tests that change it), and TestClients of apps over such copies."""

from __future__ import annotations

from pathlib import Path

import pytest
from server_helpers import VOXEL, Synth, client_for, copy_data, make_synth, seed_space


@pytest.fixture(scope="session")
def synth(tmp_path_factory) -> Synth:
    root = tmp_path_factory.mktemp("synth")
    return make_synth(root, room_seed=4, n_objects=6, n_frames=12, width=160, height=120, seed=4)


@pytest.fixture(scope="session")
def seeded(synth, tmp_path_factory) -> Path:
    """A data directory with space ``home``: v000 = day 1, v001 = day 2 (read-only: copy it)."""
    data = tmp_path_factory.mktemp("seeded") / "data"
    return seed_space(data, "home", synth, voxel=VOXEL, description="test room")


@pytest.fixture
def data_dir(seeded, tmp_path) -> Path:
    """A private copy of the seeded data directory."""
    return copy_data(seeded, tmp_path / "data")


@pytest.fixture
def client(synth, data_dir):
    """A TestClient (bearer token set) of an app over a private copy of the seeded data."""
    with client_for(synth, data_dir) as c:
        yield c


@pytest.fixture(scope="module")
def shared_client(synth, seeded, tmp_path_factory):
    """One TestClient per module for tests that only read (or clean up after themselves)."""
    data = copy_data(seeded, tmp_path_factory.mktemp("shared") / "data")
    with client_for(synth, data) as c:
        yield c
