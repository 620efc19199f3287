"""Fixtures for the encoder tests: models are built once per session (they are the slow part)."""

from __future__ import annotations

import pytest
import torch
from encoder_fakes import TINY_OPENCLIP, FakeEncoder


@pytest.fixture
def fake_encoder() -> FakeEncoder:
    return FakeEncoder()


@pytest.fixture(scope="session")
def lite0():
    """The real bridge encoder (EfficientNet-Lite0 + MiniLM), CPU."""
    from insitu.models import load_encoder

    return load_encoder("bridge:lite0", device="cpu")


@pytest.fixture(scope="session")
def tiny_openclip_ckpt(tmp_path_factory):
    """A randomly initialised tiny OpenCLIP model saved as a checkpoint file."""
    import open_clip

    from insitu.models.openclip import register_openclip_config

    register_openclip_config("insitu-tiny", TINY_OPENCLIP)
    torch.manual_seed(0)
    model = open_clip.create_model("insitu-tiny")
    path = tmp_path_factory.mktemp("openclip") / "tiny.pt"
    torch.save(model.state_dict(), path)
    return path
