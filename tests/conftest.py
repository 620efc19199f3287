"""Shared fixtures: real captures from ../shared/data, device selection, gpu marker."""

from __future__ import annotations

# First, before torch: insitu's thread budget must be in place when OpenMP loads.
import insitu  # noqa: F401

# isort: split
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def _bridge_classes(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("bridge-classes")


@pytest.fixture(autouse=True)
def _own_feature_cache(tmp_path_factory, monkeypatch, _bridge_classes):
    """Commands that cache feature maps by default write into a folder of each test's own,
    never into the user's cache (and never read maps another test wrote). The bridge's
    class-name embeddings, a pure function of its weights, are shared by the session."""
    cache = tmp_path_factory.mktemp("feature-cache")
    (cache / "bridge-classes").symlink_to(_bridge_classes, target_is_directory=True)
    monkeypatch.setenv("INSITU_CACHE", str(cache))


@pytest.fixture(scope="session")
def redkitchen() -> Path:
    path = DATA / "7scenes-redkitchen"
    if not path.is_dir():
        pytest.skip(f"real capture not present: {path}")
    return path


@pytest.fixture(scope="session")
def tum_rpy() -> Path:
    path = DATA / "tum-fr1-rpy"
    if not path.is_dir():
        pytest.skip(f"real capture not present: {path}")
    return path
