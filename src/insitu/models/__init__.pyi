# Types of the names `insitu.models` loads on first use (lazy_loader.attach_stub reads this
# file at import time: every name here is served from its submodule).
from .base import Encoder, FeatureMap, TextEncoder, WeightsNotFound
from .cache import CachedEncoder, FeatureCache, default_cache_dir, frame_hash
from .registry import (
    EncoderInfo,
    list_encoders,
    load_encoder,
    load_text_encoder,
    register_encoder,
    unregister_encoder,
)
from .segment import (
    Segmenter,
    ZeroShotSegmenter,
    load_segmenter,
    register_segmenter,
)
from .vocabulary import Vocabulary, coco_panoptic

__all__ = [
    "CachedEncoder",
    "Encoder",
    "EncoderInfo",
    "FeatureCache",
    "FeatureMap",
    "Segmenter",
    "TextEncoder",
    "Vocabulary",
    "WeightsNotFound",
    "ZeroShotSegmenter",
    "coco_panoptic",
    "default_cache_dir",
    "frame_hash",
    "list_encoders",
    "load_encoder",
    "load_segmenter",
    "load_text_encoder",
    "register_encoder",
    "register_segmenter",
    "unregister_encoder",
]
