"""Fixtures of the server tests: tiny synthetic captures (day 1 and day 2 of one room), the
oracle encoder, a data directory with both processed (built once per session and copied for
tests that change it), and TestClients of apps over such copies."""

from __future__ import annotations

from pathlib import Path

import pytest
from server_helpers import VOXEL, Synth, client_for, copy_data

from insitu.fusion import FusionConfig
from insitu.spaces import ProcessOptions, process_capture
from insitu.store import Store
from insitu.synth import CLASS_NAMES, make_day2, make_room, write_capture
from insitu.synth.oracle import OracleEncoder


@pytest.fixture(scope="session")
def synth(tmp_path_factory) -> Synth:
    root = tmp_path_factory.mktemp("synth")
    room = make_room(4, n_objects=6)
    room2, changes = make_day2(room, 5, n_moved=1, n_removed=1, n_added=1)
    size = {"n_frames": 12, "width": 160, "height": 120, "seed": 4}
    day1 = write_capture(room, root / "day1", **size)
    day2 = write_capture(room2, root / "day2", changes=changes, **size)
    vocab = root / "classes.txt"
    stuff = ("floor", "wall", "ceiling")
    vocab.write_text("\n".join(n + (" [stuff]" if n in stuff else "") for n in CLASS_NAMES))
    return Synth(day1, day2, vocab, OracleEncoder([day1, day2], dim=16))


@pytest.fixture(scope="session")
def seeded(synth, tmp_path_factory) -> Path:
    """A data directory with space ``home``: v000 = day 1, v001 = day 2 (read-only: copy it)."""
    data = tmp_path_factory.mktemp("seeded") / "data"
    opts = ProcessOptions(fusion=FusionConfig(voxel_size_m=VOXEL), vocabulary_file=str(synth.vocab))
    with Store(data) as store:
        store.create_space("home", description="test room")
        for cap in (synth.day1, synth.day2):
            process_capture(store, "home", cap, opts, encoder=synth.encoder, progress=False)
    return data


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
