"""Per-pixel class probabilities over a vocabulary, behind one ``Segmenter`` protocol.

The default, :class:`ZeroShotSegmenter`, classifies an encoder's dense features against text
embeddings of the vocabulary ("a photo of {name}"), softmax with a temperature: semantics
need no extra network and no download, and follow the encoder's cell grid exactly.

A real panoptic network (e.g. Mask2Former via ``transformers``) plugs in as another
``Segmenter``: it returns a :class:`~insitu.models.FeatureMap` of C probabilities per cell
(its own grid, usually every pixel or a downsampled one, with exact cell positions) over
``vocabulary.names``, and is registered with :func:`register_segmenter`. Not built in yet.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from insitu.defaults import DEFAULT_TEMPLATE
from insitu.errors import ConfigError, ShapeError
from insitu.models.base import Encoder, FeatureMap
from insitu.models.vocabulary import Vocabulary, coco_panoptic

PROMPT_TEMPLATE = DEFAULT_TEMPLATE
"""The one prompt policy: class names for zero-shot semantics and search texts alike."""


@runtime_checkable
class Segmenter(Protocol):
    """Per-cell class probabilities over ``vocabulary``."""

    name: str
    vocabulary: Vocabulary

    def segment(self, rgb: np.ndarray, features: FeatureMap | None = None) -> FeatureMap:
        """(h, w, C) probabilities (each cell sums to 1) for one (H, W, 3) uint8 image.

        ``features``: the encoder's dense map of this image when the caller has it already
        (a segmenter that needs it then does not re-encode; others may ignore it).
        """
        ...


class ZeroShotSegmenter:
    """Zero-shot classification of an encoder's dense features.

    Args:
        encoder: the vision-language encoder whose space the features live in.
        vocabulary: classes (default: the 133 COCO-panoptic names).
        template: prompt per class name.
        temperature: softmax temperature on cosine similarities; default: the encoder's
            ``zero_shot_temperature`` (CLIP: 1 / logit_scale = 0.01), else 0.01.
    """

    def __init__(
        self,
        encoder: Encoder,
        vocabulary: Vocabulary | None = None,
        *,
        template: str = DEFAULT_TEMPLATE,
        temperature: float | None = None,
    ) -> None:
        if "{}" not in template:
            raise ConfigError(f"template must contain '{{}}', got {template!r}")
        self.encoder = encoder
        self.vocabulary = vocabulary or coco_panoptic()
        self.template = template
        self.temperature = float(
            temperature
            if temperature is not None
            else getattr(encoder, "zero_shot_temperature", 0.01)
        )
        if not self.temperature > 0:
            raise ConfigError(f"temperature must be > 0, got {self.temperature}")
        self.name = f"zeroshot[{encoder.name}]"
        prompts = [template.format(n) for n in self.vocabulary.names]
        self.text_embeddings = torch.as_tensor(encoder.encode_text(prompts)).float()  # (C, D)

    def probabilities(self, features: FeatureMap) -> FeatureMap:
        """(h, w, D) unit features -> (h, w, C) class probabilities on the same cells."""
        if features.dim != self.text_embeddings.shape[1]:
            raise ShapeError(
                f"{self.name}: features have D={features.dim}, the encoder's texts "
                f"D={self.text_embeddings.shape[1]} (features from another encoder?)"
            )
        logits = features.features.float() @ self.text_embeddings.T.to(features.features.device)
        probs = torch.softmax(logits / self.temperature, dim=-1)
        return FeatureMap(probs, features.x, features.y, features.image_hw)

    def segment(self, rgb: np.ndarray, features: FeatureMap | None = None) -> FeatureMap:
        if features is None:
            features = self.encoder.encode_image_dense(rgb)
        return self.probabilities(features)


SegmenterFactory = Callable[..., Segmenter]
"""``factory(*, encoder, vocabulary, **options) -> Segmenter``."""


def _zeroshot(*, encoder: Encoder, vocabulary: Vocabulary | None = None, **options) -> Segmenter:
    return ZeroShotSegmenter(encoder, vocabulary, **options)


SEGMENTERS: dict[str, SegmenterFactory] = {"zeroshot": _zeroshot}
"""Segmenters by name; a panoptic network registers itself here."""


def register_segmenter(name: str, factory: SegmenterFactory) -> None:
    """Make ``load_segmenter(name, ...)`` build ``factory(encoder=..., vocabulary=...)``."""
    SEGMENTERS[name] = factory


def load_segmenter(
    name: str = "zeroshot", *, encoder: Encoder, vocabulary: Vocabulary | None = None, **options
) -> Segmenter:
    """Build a registered segmenter (``zeroshot`` is built in)."""
    if name not in SEGMENTERS:
        raise ConfigError(f"unknown segmenter {name!r}; known: {', '.join(sorted(SEGMENTERS))}")
    return SEGMENTERS[name](encoder=encoder, vocabulary=vocabulary, **options)
