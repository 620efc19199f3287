"""The encoder protocol every vision-language backend implements, and its feature-map type.

Torch is imported where a feature map is made, not here: a search (the text side of an
encoder, :class:`TextEncoder`) runs without it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    import torch

from insitu.errors import NotFound, ShapeError


class WeightsNotFound(NotFound):
    """An encoder's weights are not on this machine; the message says where they were looked
    for and how to provide them."""


@dataclass(frozen=True, eq=False)
class FeatureMap:
    """Dense per-cell features of one colour image, with the exact position of every cell.

    Cells form a separable grid: cell (i, j) was computed around colour-image pixel
    ``(x[j], y[i])`` (pixel-centre coordinates, 0 = centre of the first pixel). Fusion samples
    the map bilinearly between cell centres at those positions, so a tiled encoder whose tiles
    are not evenly spread over the image is still sampled where it was computed.

    Attributes:
        features: (h, w, D) float tensor; unit vectors (or probabilities for a class map).
        x: (w,) increasing float tensor, the cells' column centres in colour-image pixels.
        y: (h,) increasing float tensor, the cells' row centres in colour-image pixels.
        image_hw: (H, W) of the colour image the positions refer to.
    """

    features: torch.Tensor
    x: torch.Tensor
    y: torch.Tensor
    image_hw: tuple[int, int]

    def __post_init__(self) -> None:
        if self.features.ndim != 3:
            raise ShapeError(
                f"FeatureMap.features: expected (h, w, D), got {tuple(self.features.shape)}"
            )
        h, w, _ = self.features.shape
        if tuple(self.x.shape) != (w,) or tuple(self.y.shape) != (h,):
            raise ShapeError(
                f"FeatureMap: x/y must have shapes ({w},)/({h},), got "
                f"{tuple(self.x.shape)}/{tuple(self.y.shape)}"
            )

    @property
    def dim(self) -> int:
        return int(self.features.shape[2])

    @staticmethod
    def regular(features: torch.Tensor, image_hw: tuple[int, int]) -> FeatureMap:
        """A map whose (h, w) cells evenly tile the image (cell centres at cell-box centres),
        as a CNN's or ViT's last feature map does."""
        import torch

        h, w, _ = features.shape
        H, W = image_hw
        x = (torch.arange(w, dtype=torch.float32) + 0.5) * (W / w) - 0.5
        y = (torch.arange(h, dtype=torch.float32) + 0.5) * (H / h) - 0.5
        return FeatureMap(features, x, y, (int(H), int(W)))

    def numpy(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(features float32 (h, w, D), x (w,), y (h,)) as numpy arrays on the CPU."""
        return (
            self.features.detach().float().cpu().numpy(),
            self.x.detach().float().cpu().numpy(),
            self.y.detach().float().cpu().numpy(),
        )


@runtime_checkable
class TextEncoder(Protocol):
    """The text side of an encoder: all a search needs (see :class:`Encoder`)."""

    name: str
    dim: int

    def encode_text(self, texts: list[str]) -> np.ndarray | torch.Tensor:
        """(N, D) float32 unit vectors on the CPU: a numpy array (the bridge) or a torch
        tensor (OpenCLIP); read them with ``np.asarray`` or ``torch.as_tensor``."""
        ...


@runtime_checkable
class Encoder(Protocol):
    """A vision-language encoder: images and texts into one space of unit vectors.

    Optional attributes that insitu reads when present (not part of the runtime check):
    ``cache_key: str``, the name plus every option that changes the image features (tiled vs
    dense, tile size, ...), which keys the feature cache; ``weights_files: tuple[str, ...]``,
    the files its weights were loaded from (the cache key fingerprints them, so replaced
    weights never read stale maps); ``zero_shot_temperature: float``, the softmax
    temperature that suits the space's cosine similarities (CLIP: 0.01).
    """

    name: str
    """Identifies the embedding space (recorded in every scene; queries never mix spaces)."""
    dim: int
    """Feature dimension D."""

    def encode_text(self, texts: list[str]) -> np.ndarray | torch.Tensor:
        """(N, D) float32 unit vectors on the CPU, as :meth:`TextEncoder.encode_text`."""
        ...

    def encode_image_dense(self, rgb: np.ndarray) -> FeatureMap:
        """Dense features of one (H, W, 3) uint8 image."""
        ...
