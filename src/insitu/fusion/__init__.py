"""Sparse multichannel TSDF fusion."""

from insitu.fusion.config import COLOR, ChannelSpec, FusionConfig
from insitu.fusion.io import load_volume, save_volume
from insitu.fusion.volume import Volume

__all__ = ["COLOR", "ChannelSpec", "FusionConfig", "Volume", "load_volume", "save_volume"]
