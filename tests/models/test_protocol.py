"""Every backend honours the Encoder protocol: shapes, unit norms, cell positions, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from encoder_fakes import FakeEncoder, random_rgb

from insitu.errors import ShapeError
from insitu.models import Encoder, load_encoder

BACKENDS = ["fake", "bridge-dense", "bridge-tiled", "openclip-tiled", "openclip-dense"]


@pytest.fixture(scope="module")
def encoders(lite0, tiny_openclip_ckpt):
    from insitu.models.bridge import BridgeConfig, BridgeEncoder

    tiled = BridgeEncoder.__new__(BridgeEncoder)
    tiled.__dict__.update(lite0.__dict__)  # share the loaded networks, change only the mode
    # 12 tiles instead of the paper's 35 keeps the test quick (the 5x7 grid is tested below)
    tiled.config = BridgeConfig(variant="lite0", mode="tiled", tile_stride_px=256)
    spec = f"openclip:insitu-tiny@{tiny_openclip_ckpt}"
    return {
        "fake": FakeEncoder(),
        "bridge-dense": lite0,
        "bridge-tiled": tiled,
        "openclip-tiled": load_encoder(spec, device="cpu"),
        "openclip-dense": load_encoder(spec, device="cpu", options={"mode": "dense"}),
    }


@pytest.mark.parametrize("backend", BACKENDS)
class TestProtocol:
    def test_is_encoder(self, encoders, backend):
        enc = encoders[backend]
        assert isinstance(enc, Encoder)
        assert isinstance(enc.name, str) and enc.name
        assert enc.dim > 0

    def test_text_unit_vectors(self, encoders, backend):
        enc = encoders[backend]
        t = enc.encode_text(["a chair", "a dining table", "a chair"])
        assert isinstance(t, np.ndarray | torch.Tensor)  # on the CPU, either (the protocol)
        t = torch.as_tensor(t)
        assert t.shape == (3, enc.dim) and t.dtype == torch.float32 and t.device.type == "cpu"
        assert torch.allclose(t.norm(dim=1), torch.ones(3), atol=1e-4)
        assert torch.allclose(t[0], t[2], atol=1e-6)

    @pytest.mark.parametrize("hw", [(96, 128), (120, 90)])
    def test_image_map(self, encoders, backend, hw):
        enc = encoders[backend]
        fm = enc.encode_image_dense(random_rgb(*hw))
        h, w, d = fm.features.shape
        assert d == enc.dim and h >= 1 and w >= 1
        assert fm.features.dtype == torch.float32 and fm.features.device.type == "cpu"
        assert torch.allclose(fm.features.norm(dim=-1), torch.ones(h, w), atol=1e-4)
        H, W = fm.image_hw
        assert (H, W) == hw or backend == "fake"
        for pos, size in ((fm.x, W), (fm.y, H)):  # pixel-centre coordinates: [-0.5, size - 0.5]
            assert bool((pos >= -0.5).all() and (pos <= size - 0.5).all()), pos
            assert bool((pos[1:] > pos[:-1]).all())

    def test_deterministic(self, encoders, backend):
        enc = encoders[backend]
        rgb = random_rgb(64, 80, seed=3)
        a, b = enc.encode_image_dense(rgb), enc.encode_image_dense(rgb.copy())
        assert torch.equal(a.features, b.features) and torch.equal(a.x, b.x)

    def test_rejects_bad_images(self, encoders, backend):
        if backend == "fake":
            pytest.skip("the toy encoder does not validate")
        enc = encoders[backend]
        with pytest.raises(ShapeError):
            enc.encode_image_dense(np.zeros((32, 32), np.uint8))
        with pytest.raises(ShapeError):
            enc.encode_image_dense(np.zeros((32, 32, 3), np.float32))


def test_tiled_grid_is_the_papers(encoders):
    """1024x768, 256 px tiles at stride 128: a 5x7 grid at the true tile centres."""
    fm = encoders["openclip-tiled"].encode_image_dense(random_rgb(480, 640))
    assert fm.features.shape[:2] == (5, 7)
    # centre of tile k is 128 k + 127.5 in 1024 px, i.e. (128 k + 128) 640 / 1024 - 0.5 in 640 px
    assert torch.allclose(fm.x, 80 * torch.arange(7) + 79.5)
    assert torch.allclose(fm.y, 80 * torch.arange(5) + 79.5)


def test_bridge_dense_cells_follow_tf_same_padding(encoders):
    """EfficientNet's stride-32 cell j sits at 32 j + 31 in its input, not 32 j + 15.5."""
    fm = encoders["bridge-dense"].encode_image_dense(random_rgb(320, 448))
    assert fm.features.shape[:2] == (10, 14)
    assert torch.allclose(fm.x, 32 * torch.arange(14) + 31.0)
    assert torch.allclose(fm.y, 32 * torch.arange(10) + 31.0)
