"""Vision-language encoders, segmenters and vocabularies, behind one protocol.

Heavy backends (OpenCLIP, the bridge's networks) are imported only when an encoder is built.
"""

from insitu.models.base import Encoder, FeatureMap, WeightsNotFound
from insitu.models.cache import CachedEncoder, FeatureCache, default_cache_dir, frame_hash
from insitu.models.registry import (
    EncoderInfo,
    list_encoders,
    load_encoder,
    register_encoder,
    unregister_encoder,
)
from insitu.models.segment import (
    Segmenter,
    ZeroShotSegmenter,
    load_segmenter,
    register_segmenter,
)
from insitu.models.vocabulary import Vocabulary, coco_panoptic

__all__ = [
    "CachedEncoder",
    "Encoder",
    "EncoderInfo",
    "FeatureCache",
    "FeatureMap",
    "Segmenter",
    "Vocabulary",
    "WeightsNotFound",
    "ZeroShotSegmenter",
    "coco_panoptic",
    "default_cache_dir",
    "frame_hash",
    "list_encoders",
    "load_encoder",
    "load_segmenter",
    "register_encoder",
    "register_segmenter",
    "unregister_encoder",
]
