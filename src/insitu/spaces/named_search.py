"""Searching a version as the user knows it: the scene's ranked objects with the user's
merges and personal names applied, and an object found by its name.

A version's searcher (its scene, fp32 features and embedded class-name negatives) is kept
for the next call: a new text then costs its own embedding and one scoring pass, not a scene
load and 133 negative embeddings.
"""

from __future__ import annotations

import dataclasses
import re
import threading
from collections import OrderedDict
from collections.abc import Mapping

import numpy as np

from insitu.errors import ConfigError
from insitu.models.cache import weights_fingerprint
from insitu.query import QueryConfig, QueryResult, RankedObject, SceneSearch
from insitu.scene.io import load_scene
from insitu.scene.scene import Scene
from insitu.spaces.encoders import cached_encoder, version_encoder_spec
from insitu.spaces.labels import current_objects_kept
from insitu.store import Store, Version

ALL_OBJECTS = 1_000_000
"""The searcher ranks every object; names and merges are applied before ``top_k`` cuts."""


def search(
    store: Store,
    space: str,
    text: str,
    *,
    version: str | int = "latest",
    encoder=None,
    config: QueryConfig | None = None,
    searcher: SceneSearch | None = None,
) -> tuple[Version, Scene, QueryResult]:
    """Search a version; returns (version, scene, result).

    The result's objects are the user's: parts of a merged object count for the object they
    were merged into (its best part decides its place), each carries its personal name, and
    objects whose personal name the text says ("Joe's chair", "where is joe's chair") come
    first, ``by_name``, with their surface lit on the heat map.

    Args:
        searcher: the version's searcher when the caller keeps its own (the server's scene
            cache); else one kept here for the next call.
    """
    config = config or QueryConfig()
    v = store.get_version(space, version)
    if searcher is None:
        searcher = _searcher(v, encoder, dataclasses.replace(config, top_k=ALL_OBJECTS))
    result = searcher(text)
    objects = current_objects_kept(store, v.space, v.name)
    return v, searcher.scene, with_names(result, searcher.scene, objects, config.top_k)


def with_names(
    result: QueryResult, scene: Scene, objects: Mapping[str, dict], top_k: int
) -> QueryResult:
    """``result`` with the user's merges and names applied (see :func:`search`)."""
    named = named_in(result.text, objects)
    by_key: dict[str, RankedObject] = {}
    for r in result.objects:
        key = r.key
        rec = objects.get(key)
        if rec is not None and rec["merged_into"]:
            key, rec = rec["merged_into"], objects[rec["merged_into"]]
        if key in by_key:
            continue
        by_key[key] = dataclasses.replace(
            r,
            key=key,
            label=(rec or {}).get("name") or key,
            class_name=(rec or {}).get("class_name", r.class_name),
            name=(rec or {}).get("name"),
            by_name=key in named,
        )
    relevance = result.relevance
    if named:
        relevance = relevance.copy()
        ids = {
            int(objects[m]["object_id"])
            for k in named
            for m in objects[k]["members"]
            if "object_id" in objects[m]
        }
        lit = np.isin(np.asarray(scene.vertex_object), list(ids))
        relevance[lit] = 1.0
        for k in named:
            if k in by_key:
                by_key[k] = dataclasses.replace(by_key[k], relevance=1.0)
    ranked = sorted(by_key.values(), key=lambda r: not r.by_name)  # stable: scores otherwise
    return dataclasses.replace(result, objects=ranked[:top_k], relevance=relevance)


def _words(text: str) -> str:
    words = re.findall(r"[\w']+", text.lower().replace("’", "'"))
    while words and words[0] in ("a", "an", "the", "my", "our"):
        words = words[1:]
    return " ".join(words)


def named_in(text: str, objects: Mapping[str, dict]) -> list[str]:
    """Keys of the live objects whose personal name the text says, as whole words
    (case, punctuation and a leading article aside)."""
    said = f" {_words(text)} "
    out = []
    for key, rec in objects.items():
        name = rec.get("name")
        if not name or rec["merged_into"] is not None:
            continue
        words = _words(name)
        if words and f" {words} " in said:
            out.append(key)
    return out


def _searcher(v: Version, encoder, config: QueryConfig) -> SceneSearch:
    key = (str(v.path), v.created.isoformat(), id(encoder), config)
    with _SEARCHERS_LOCK:
        searcher, weights = _SEARCHERS.get(key, (None, None))
    # Weights replaced on disk since (a stat, not a hash): open afresh, which checks them.
    if searcher is not None and _weights_stamp(searcher.encoder) != weights:
        searcher = None
    if searcher is None:
        scene = load_scene(v.path)
        enc = encoder or cached_encoder(version_encoder_spec(v, scene))
        if enc.name != scene.encoder_name:
            raise ConfigError(f"version {v.name} was made with encoder {scene.encoder_name!r}")
        searcher = SceneSearch(scene, enc, config)
        weights = _weights_stamp(enc)
    with _SEARCHERS_LOCK:
        _SEARCHERS[key] = (searcher, weights)
        _SEARCHERS.move_to_end(key)
        while len(_SEARCHERS) > _SEARCHERS_KEPT:
            _SEARCHERS.popitem(last=False)
    return searcher


def _weights_stamp(encoder) -> str | None:
    files = tuple(getattr(encoder, "weights_files", ()))
    try:
        return weights_fingerprint(files) if files else None
    except OSError:  # a weight file is gone: never equal, so the version is opened (checked)
        return "missing"


_SEARCHERS: OrderedDict[tuple, tuple[SceneSearch, str | None]] = OrderedDict()
"""Recently searched versions (versions never change; the key has the creation time, so a
deleted and re-made version is a new entry). ``id(encoder)``: a caller's own encoder object
is kept alive by its searcher, so its id is not reused while the entry lives. Each searcher
is kept with the stamp of its encoder's weight files."""
_SEARCHERS_KEPT = 4
_SEARCHERS_LOCK = threading.Lock()
