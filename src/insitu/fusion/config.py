"""Fusion parameters and channel declarations."""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass

from insitu.errors import ConfigError

_NAME = re.compile(r"^[a-z][a-z0-9_]{0,31}$")


@dataclass(frozen=True)
class FusionConfig:
    """Parameters of a sparse TSDF volume."""

    voxel_size_m: float = 0.04
    """Edge of one voxel in metres (the paper's default: 4 cm)."""
    trunc_voxels: float = 3.0
    """Truncation distance of the signed distance, in voxels (the paper: 3)."""
    depth_max_m: float | None = None
    """Depth beyond this is ignored during integration (None: use all valid depth)."""
    block_voxels: int = 8
    """Voxels per block edge; blocks are the unit of allocation."""
    weight_mode: str = "uniform"
    """Per-view weights: ``uniform`` (1 per view, as the paper) or ``quality`` (down-weights
    grazing angles, far depth and low device confidence; see ``insitu.fusion.weights``)."""
    channel_band_voxels: float = 2.0
    """Channels fed from maps (features, class probabilities) sample only voxels within this
    many voxels of each frame's surface (the scene reads them within 1 voxel of the fused
    one), not the whole truncation band: the rows of pooled channels, most of a semantic
    volume's memory, follow this band's thickness. Colour samples the whole band (the mesh
    interpolates it across the surface)."""
    channel_cell_m: float = 0.04
    """Pooled channels (features, class probabilities) keep one row per cell of ``p^3``
    voxels, ``p`` the largest power of two with ``p * voxel_size_m <= channel_cell_m`` that
    divides ``block_voxels``: 1 at 4 cm and above, 2 at 2 cm, 4 at 1 cm. What the encoders
    see resolves no finer (one cell of a dense feature map spans 14 pixels or more, 4 cm at
    1.5 m from a 640-pixel camera), so finer rows would only repeat it, at 4-8 times the
    memory of a semantic volume. 0: a row per voxel."""
    alloc_pixel_stride: int | None = None
    """Depth pixels sampled for block allocation (every N-th per axis). None: about 160
    samples across the image width; the claimed region grows to cover the gaps."""

    def __post_init__(self) -> None:
        if not 0.001 <= self.voxel_size_m <= 1.0:
            raise ConfigError(f"voxel_size_m must be in [0.001, 1] m, got {self.voxel_size_m}")
        if not 1.0 <= self.trunc_voxels <= 20.0:
            raise ConfigError(f"trunc_voxels must be in [1, 20], got {self.trunc_voxels}")
        if self.block_voxels not in (4, 8, 16):
            raise ConfigError(f"block_voxels must be 4, 8 or 16, got {self.block_voxels}")
        if self.depth_max_m is not None and not self.depth_max_m > 0:
            raise ConfigError(f"depth_max_m must be > 0, got {self.depth_max_m}")
        if self.weight_mode not in ("uniform", "quality"):
            raise ConfigError(
                f"weight_mode must be 'uniform' or 'quality', got {self.weight_mode!r}"
            )
        if not 0 < self.channel_band_voxels <= self.trunc_voxels:
            raise ConfigError(
                f"channel_band_voxels must be in (0, trunc_voxels = {self.trunc_voxels}], "
                f"got {self.channel_band_voxels}"
            )
        if not 0 <= self.channel_cell_m <= 1.0:
            raise ConfigError(f"channel_cell_m must be in [0, 1] m, got {self.channel_cell_m}")
        if self.alloc_pixel_stride is not None and not 1 <= self.alloc_pixel_stride <= 16:
            raise ConfigError(
                f"alloc_pixel_stride must be in [1, 16], got {self.alloc_pixel_stride}"
            )

    @property
    def trunc_m(self) -> float:
        return self.voxel_size_m * self.trunc_voxels

    @property
    def channel_band_m(self) -> float:
        return self.voxel_size_m * self.channel_band_voxels

    @property
    def channel_cell_voxels(self) -> int:
        """Voxels per edge of a pooled channel's cell (see ``channel_cell_m``)."""
        p = 1
        while 2 * p <= self.block_voxels and 2 * p * self.voxel_size_m <= self.channel_cell_m * (
            1 + 1e-6
        ):
            p *= 2
        return p

    @property
    def block_m(self) -> float:
        return self.voxel_size_m * self.block_voxels

    def pixel_stride(self, width: int) -> int:
        if self.alloc_pixel_stride is not None:
            return self.alloc_pixel_stride
        return max(1, min(8, round(width / 160)))

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ChannelSpec:
    """A named per-voxel channel fused by running average within the truncation band.

    Attributes:
        name: identifier (lower-case letters, digits, underscore); ``color`` is fed from the
            frames' RGB, every other channel from a per-frame map given to ``integrate``.
        width: number of values per voxel (3 for colour, D for features, C for classes).
        pooled: store rows only for voxels that receive a sample (wide channels: features,
            class probabilities) instead of for every voxel of every block.
    """

    name: str
    width: int
    pooled: bool = False

    def __post_init__(self) -> None:
        if not _NAME.match(self.name):
            raise ConfigError(f"channel name {self.name!r} must match {_NAME.pattern}")
        if not 1 <= self.width <= 65536:
            raise ConfigError(
                f"channel {self.name!r}: width must be in [1, 65536], got {self.width}"
            )


COLOR = ChannelSpec("color", 3)
