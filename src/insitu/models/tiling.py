"""Image helpers shared by the encoders: input checks, resizing, tile geometry.

Pixel coordinates are pixel-centre coordinates: 0 is the centre of the first pixel, so an
image of width W spans [-0.5, W - 0.5]. Resizing W -> W' maps x' to x = (x' + 0.5) W / W' - 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from insitu.errors import ConfigError, ShapeError


def check_rgb(rgb: np.ndarray, where: str = "rgb") -> np.ndarray:
    """Validate one (H, W, 3) uint8 image; returns it C-contiguous."""
    if not isinstance(rgb, np.ndarray):
        raise ShapeError(f"{where}: expected a numpy array, got {type(rgb).__name__}")
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ShapeError(f"{where}: expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if rgb.shape[0] < 8 or rgb.shape[1] < 8:
        raise ShapeError(f"{where}: image too small ({rgb.shape[1]}x{rgb.shape[0]} px)")
    return np.ascontiguousarray(rgb)


def to_tensor(rgb: np.ndarray, device: torch.device) -> torch.Tensor:
    """(H, W, 3) uint8 -> (1, 3, H, W) float32 in [0, 255] on ``device``."""
    if not rgb.flags.writeable:  # torch.from_numpy warns on read-only arrays
        rgb = rgb.copy()
    return torch.from_numpy(rgb).to(device).permute(2, 0, 1)[None].float()


def resize(x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear (antialiased when shrinking) resize of a (B, C, H, W) tensor to ``hw``."""
    if tuple(x.shape[-2:]) == tuple(hw):
        return x
    shrink = hw[0] < x.shape[-2] or hw[1] < x.shape[-1]
    return F.interpolate(x, size=hw, mode="bilinear", align_corners=False, antialias=shrink)


def fit_long_side(hw: tuple[int, int], long_side: int, multiple: int) -> tuple[int, int]:
    """(H', W') with the long side near ``long_side``, aspect kept, both multiples of
    ``multiple`` (at least one multiple)."""
    H, W = hw
    scale = long_side / max(H, W)
    return (
        max(multiple, round(H * scale / multiple) * multiple),
        max(multiple, round(W * scale / multiple) * multiple),
    )


def rescale_positions(pos: torch.Tensor, size_from: int, size_to: int) -> torch.Tensor:
    """Pixel-centre coordinates in an axis of length ``size_from`` -> one of ``size_to``."""
    return (pos + 0.5) * (size_to / size_from) - 0.5


def tile_starts(size: int, tile: int, stride: int) -> list[int]:
    """Start offsets of tiles of ``tile`` px at ``stride`` covering an axis of ``size`` px;
    a last tile flush with the far edge is added when the stride does not divide evenly."""
    if tile > size:
        return [0]
    starts = list(range(0, size - tile + 1, stride))
    if starts[-1] + tile < size:
        starts.append(size - tile)
    return starts


@dataclass(frozen=True)
class TileGrid:
    """Tiles over an image resized to ``resized_hw``; cells sit at the tiles' true centres.

    Attributes:
        resized_hw: (H', W') the image is resized to before tiling.
        tile_px: tile side in resized pixels (clipped to the image).
        ys, xs: tile start offsets (rows, columns) in resized pixels.
    """

    resized_hw: tuple[int, int]
    tile_px: tuple[int, int]
    ys: tuple[int, ...]
    xs: tuple[int, ...]

    @staticmethod
    def build(
        image_hw: tuple[int, int],
        *,
        resize_wh: tuple[int, int] | None,
        tile_px: int,
        stride_px: int,
    ) -> TileGrid:
        if tile_px < 8 or stride_px < 1:
            raise ConfigError(
                f"tile_px must be >= 8 and stride_px >= 1, got {tile_px}, {stride_px}"
            )
        rh, rw = (resize_wh[1], resize_wh[0]) if resize_wh else image_hw
        th, tw = min(tile_px, rh), min(tile_px, rw)
        return TileGrid(
            (rh, rw),
            (th, tw),
            tuple(tile_starts(rh, th, stride_px)),
            tuple(tile_starts(rw, tw, stride_px)),
        )

    def centres(self, image_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """(x (w,), y (h,)) tile centres in the ORIGINAL image's pixel-centre coordinates."""
        th, tw = self.tile_px
        y = torch.tensor([s + (th - 1) / 2 for s in self.ys], dtype=torch.float32)
        x = torch.tensor([s + (tw - 1) / 2 for s in self.xs], dtype=torch.float32)
        return (
            rescale_positions(x, self.resized_hw[1], image_hw[1]),
            rescale_positions(y, self.resized_hw[0], image_hw[0]),
        )

    def crops(self, image: torch.Tensor) -> torch.Tensor:
        """(1, 3, H, W) image -> (h * w, 3, th, tw) tiles in row-major order."""
        img = resize(image, self.resized_hw)
        th, tw = self.tile_px
        return torch.cat([img[:, :, y : y + th, x : x + tw] for y in self.ys for x in self.xs])
