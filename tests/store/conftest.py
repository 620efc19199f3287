"""Fixtures for the store tests: a fresh data directory and an open store per test."""

from __future__ import annotations

from pathlib import Path

import pytest

from insitu.store import Store


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    return tmp_path / "data"


@pytest.fixture
def store(data_dir: Path):
    with Store(data_dir) as s:
        yield s
