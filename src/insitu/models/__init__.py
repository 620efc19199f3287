"""Vision-language encoders, segmenters and vocabularies, behind one protocol."""

from insitu.models.base import Encoder, FeatureMap

__all__ = ["Encoder", "FeatureMap"]
