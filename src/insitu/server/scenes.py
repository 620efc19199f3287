"""Open versions for meshes and search: a small LRU cache of scenes (memory-mapped) and their
searchers (fp32 features, text-embedding cache), plus mesh encoding.

A cache entry is keyed by space, version and the version's creation time, so a deleted and
re-created space never sees another's scene. The cache is derived state only: losing it on a
restart costs a reload, nothing else.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from insitu.errors import ConfigError, Conflict
from insitu.models.base import Encoder
from insitu.query import QueryConfig, SceneSearch
from insitu.scene.io import load_scene
from insitu.scene.mesh import Mesh
from insitu.scene.scene import Scene
from insitu.spaces import version_encoder_spec
from insitu.store import Store, Version

EncoderFactory = Callable[[str], Encoder]
"""``factory(spec) -> encoder``; the spec is the full encoder spec stored in a version's
manifest (older versions: the embedding space's name)."""

MEDIA = {"glb": "model/gltf-binary", "ply": "application/x-ply"}
"""Content types of mesh responses."""


@dataclass
class _Entry:
    scene: Scene
    search: SceneSearch | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)


class SceneCache:
    """Scenes and searchers of recently used versions (at most ``size`` of them)."""

    def __init__(self, store: Store, encoder_for: EncoderFactory, *, size: int = 4) -> None:
        self.store, self.encoder_for, self.size = store, encoder_for, size
        self._entries: OrderedDict[tuple, _Entry] = OrderedDict()
        self._lock = threading.Lock()

    def _entry(self, v: Version) -> _Entry:
        key = (v.space.lower(), v.name, v.created.isoformat())
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
                return entry
        scene = load_scene(v.path)  # outside the lock: other versions stay served
        if scene.mesh.n_faces == 0:  # made before empty versions were refused
            raise Conflict(
                f"{v.space}/{v.name} has an empty mesh (no surface was reconstructed from its "
                "capture): there is nothing to show, search or compare"
            )
        entry = _Entry(scene)
        with self._lock:
            entry = self._entries.setdefault(key, entry)
            self._entries.move_to_end(key)
            while len(self._entries) > self.size:
                self._entries.popitem(last=False)
        return entry

    def scene(self, v: Version) -> Scene:
        return self._entry(v).scene

    def search(self, v: Version) -> SceneSearch:
        entry = self._entry(v)
        with entry.lock:
            if entry.search is None:
                encoder = self.encoder_for(version_encoder_spec(v, entry.scene))
                # A server searches many times: torch's fp16 product is worth its import.
                entry.search = SceneSearch(
                    entry.scene, encoder, QueryConfig(top_k=1000), use_torch=True
                )
            return entry.search

    def evict_all(self) -> None:
        with self._lock:
            self._entries.clear()

    def evict(self, space: str, version: str | None = None) -> None:
        """Drop a deleted space's (or version's) entries, so their files' memory maps close."""
        with self._lock:
            for key in [k for k in self._entries if k[0] == space.lower()]:
                if version is None or key[1] == version:
                    del self._entries[key]


def encode_mesh(
    mesh: Mesh, fmt: str, colors: np.ndarray | None = None, *, up: np.ndarray | None = None
) -> bytes:
    """The mesh as GLB or binary PLY bytes, with ``colors`` (V, 3|4) uint8 if given,
    gravity-aligned on ``up`` (see :meth:`insitu.scene.mesh.Mesh.encode`)."""
    if fmt not in MEDIA:
        raise ConfigError(f"mesh format must be one of {', '.join(MEDIA)}, got {fmt!r}")
    if mesh.n_faces == 0:
        raise ConfigError("the mesh has no faces")
    return mesh.encode(fmt, colors, up=up)
