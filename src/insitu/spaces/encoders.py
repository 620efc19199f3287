"""The encoders of search and processing, loaded once per process, apart from the pipeline:
a search (a cold ``insitu query``) imports no fusion or meshing kernels."""

from __future__ import annotations

from functools import lru_cache

from insitu.models.cache import TextMemo, default_cache_dir
from insitu.models.registry import check_weights, load_encoder, load_text_encoder
from insitu.scene.scene import Scene
from insitu.store import Version


@lru_cache(maxsize=4)
def loaded_encoder(spec: str, device: str | None = None):
    """One loaded encoder per spec per process (models take seconds to load)."""
    return load_encoder(spec, device=device)


@lru_cache(maxsize=4)
def cached_encoder(spec: str, device: str | None = None) -> TextMemo:
    """The searching encoder: the text side of the spec's encoder
    (:func:`~insitu.models.registry.load_text_encoder`: the bridge's loads no torch and no
    image model) remembering its text embeddings, in memory and in the user cache folder:
    every search of every version shares the class-name negatives, and a new process embeds
    only texts never seen before."""
    return TextMemo(load_text_encoder(spec, device=device), root=default_cache_dir())


def version_encoder_spec(v: Version, scene: Scene) -> str:
    """The spec that loads the encoder a version was made with: the full spec stored in its
    manifest (a checkpoint's whole path), else (older versions) the embedding space's name.

    Raises:
        ConfigError: the checkpoint file has changed since (another SHA-256).
    """
    spec = v.manifest.get("encoder_spec") or scene.encoder_name
    check_weights(spec, v.manifest.get("encoder_weights_sha256"), what=f"version {v.name}")
    return spec
