"""Small deterministic stand-ins shared by the encoder tests."""

from __future__ import annotations

import hashlib

import numpy as np
import torch
import torch.nn.functional as F

from insitu.models import FeatureMap

TINY_OPENCLIP = {  # an open_clip architecture small enough for tests
    "embed_dim": 32,
    "vision_cfg": {"image_size": 32, "layers": 2, "width": 64, "patch_size": 8, "head_width": 32},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2},
}


class FakeEncoder:
    """Deterministic toy encoder: 8 px cells, features = fixed projection of mean colour.

    Counts its model calls, so cache tests can check that a second pass does none.
    """

    dim = 16

    def __init__(self, name: str = "fake", *, cell_px: int = 8) -> None:
        self.name = name
        self.cell_px = cell_px
        self.image_calls = 0
        self.text_calls = 0
        gen = torch.Generator().manual_seed(0)
        self._proj = torch.randn(4, self.dim, generator=gen)

    def encode_text(self, texts: list[str]) -> torch.Tensor:
        self.text_calls += 1
        out = []
        for t in texts:
            seed = int.from_bytes(hashlib.sha256(t.encode()).digest()[:4], "little")
            out.append(torch.randn(self.dim, generator=torch.Generator().manual_seed(seed)))
        return F.normalize(torch.stack(out), dim=-1) if out else torch.zeros(0, self.dim)

    def encode_image_dense(self, rgb: np.ndarray) -> FeatureMap:
        self.image_calls += 1
        H, W = rgb.shape[:2]
        c = self.cell_px
        x = torch.tensor(rgb[: H // c * c, : W // c * c], dtype=torch.float32) / 255
        cells = x.reshape(H // c, c, W // c, c, 3).mean((1, 3))
        feats = torch.cat([cells, torch.ones_like(cells[..., :1])], -1) @ self._proj
        return FeatureMap.regular(F.normalize(feats, dim=-1), (H // c * c, W // c * c))


def random_rgb(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
