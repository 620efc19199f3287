"""Search while scanning: a live session's scene searched the way a stored version is
(:class:`insitu.query.SceneSearch`, the one scorer), and the per-vertex relevance carried
onto the live mesh's chunks, so a viewer paints the heat map on the mesh it is growing.

The scene's mesh and the chunks are two meshings of the same volume: a chunk vertex takes
the relevance of the scene vertex at its place (the nearest within one voxel; the same
point when both were meshed from the same frames). A chunk vertex with none (a surface
meshed after the scene was built) gets relevance 0 until the next search.

Why the whole heat map is computed again when the scene changes, rather than only the new
chunks scored: relevance is standardised over all of the scene's vertices (and blended with
each object's pooled feature), so a new frame can move the relevance of every vertex, not
only of those it touched; scores of old chunks kept beside new ones would be on different
scales. A new search costs what the objects cost anyway (the scene, built once per new
frames and shared by every viewer), one matrix-vector product and a nearest-vertex lookup
per changed chunk; the texts' embeddings are kept for the session.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from insitu.query import QueryConfig, QueryResult, SceneSearch, heat_colors
from insitu.scene.scene import Scene


@dataclass
class ChunkHeat:
    key: tuple[int, int, int]
    revision: int
    """The chunk's mesh revision these values belong to (its vertex order)."""
    relevance: np.ndarray
    """(V,) float32 in [0, 1] per vertex of the chunk's mesh."""
    colors: np.ndarray
    """(V, 3) uint8 heat colours (:func:`insitu.query.heat_colors`, the search's range)."""


@dataclass
class LiveSearchResult:
    fused: int
    """Frames fused into the scene searched."""
    scene: Scene
    result: QueryResult
    seq: int = 0
    """The mesh sequence number of the chunks in ``chunks``."""
    chunks: list[ChunkHeat] | None = None
    scene_s: float = 0.0
    """Seconds this search waited for the scene (built again, or by another search)."""


class LiveSearch:
    """The search of one live session (thread-safe: viewers' requests share it)."""

    def __init__(self, session) -> None:
        self.session = session
        self._lock = threading.Lock()
        self._texts: dict = _class_name_embeddings(session.segmenter, QueryConfig().template)
        self._scene: Scene | None = None
        self._searcher: SceneSearch | None = None
        self._tree: cKDTree | None = None
        self._where: dict[tuple, np.ndarray] = {}
        """Chunk (key, revision) -> the scene vertex of each of its vertices (-1: none)."""

    def __call__(self, text: str, *, heat: bool = False) -> LiveSearchResult:
        """Search what is fused so far; with ``heat``, also the relevance and heat colours
        of every chunk of the live mesh.

        Raises:
            Conflict: no frame is fused yet.
            ConfigError: the text is empty.
        """
        session = self.session
        with self._lock:
            t0 = time.perf_counter()
            fused, scene = session.scene_fused()
            scene_s = time.perf_counter() - t0
            if scene is not self._scene:
                self._scene, self._where, self._tree = scene, {}, None
                self._searcher = SceneSearch(
                    scene, session.encoder, QueryConfig(top_k=1000), text_cache=self._texts
                )
            result = self._searcher(text)
            out = LiveSearchResult(fused, scene, result, scene_s=scene_s)
            if heat:
                out.seq, out.chunks = self._heat(result)
        return out

    def _heat(self, result: QueryResult) -> tuple[int, list[ChunkHeat]]:
        mesh = self.session.mesh
        seq = mesh.seq
        chunks = [c for c in mesh.since(0) if c.revision <= seq]
        low, high = result.heat_range()
        out = []
        for c in chunks:
            where = self._scene_vertices(c)
            rel = np.where(where >= 0, result.relevance[np.maximum(where, 0)], 0)
            rel = rel.astype(np.float32)
            out.append(
                ChunkHeat(c.key, c.revision, rel, heat_colors(rel, c.mesh.colors, low, high))
            )
        return seq, out

    def _scene_vertices(self, chunk) -> np.ndarray:
        found = self._where.get((chunk.key, chunk.revision))
        if found is not None:
            return found
        scene = self._scene
        if self._tree is None:
            self._tree = cKDTree(np.asarray(scene.mesh.vertices, dtype=np.float64))
        n = scene.mesh.n_vertices
        if chunk.mesh.n_vertices == 0 or n == 0:
            found = np.full(chunk.mesh.n_vertices, -1, dtype=np.int64)
        else:
            d, j = self._tree.query(
                np.asarray(chunk.mesh.vertices, np.float64), distance_upper_bound=scene.voxel_size_m
            )
            found = np.where(np.isfinite(d), j, -1).astype(np.int64)
        self._where[(chunk.key, chunk.revision)] = found
        return found


def _class_name_embeddings(segmenter, template: str) -> dict:
    """The vocabulary's prompt embeddings the session's segmenter computed already, by
    class name: the search's negatives, so a first search embeds only its own text (the
    same prompts; a segmenter with another template gives none)."""
    names = getattr(segmenter.vocabulary, "names", None)
    if getattr(segmenter, "template", None) != template or names is None:
        return {}
    return dict(zip(names, segmenter.text_embeddings.float().cpu(), strict=True))
