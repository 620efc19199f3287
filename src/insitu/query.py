"""Natural-language search over a scene: per-vertex relevance and ranked objects.

Method (the paper's, with its reference code's bugs fixed, then calibrated): the query is
embedded with the prompt template and compared with every vertex's fused feature relative to
negatives, the scene vocabulary's class names, by CLIP-Surgery "feature surgery". Surgery
subtracts from each vertex/text similarity the part every text shares: with class weights ``w``
from the scene's global feature (the analogue of CLIP's class token; the reference took vertex
0 instead),

    sim_q(v) = f_v . (w_q t_q - mean_k w_k t_k)

which is one matrix-vector product per query (the reference built a V x T x D tensor, which
is why it ran out of memory at 2 cm). The query's own text is never one of the negatives and
nothing carries over from one query to the next.

Each vertex's similarity is blended with its object's (the object's pooled feature), so a heat
map follows objects rather than the noise of single cells, and the result is standardised over
the scene's vertices: ``z = (sim - mean) / std``. A text that sits close to every feature (a
"hub" of the embedding space) then no longer lights up the whole room; ``z`` says how unusual
a vertex's evidence is in this scene. The heat map's relevance maps ``z`` = 0 (typical) to 0
and ``z`` = ``QueryConfig.full_z`` to 1. Objects rank by their own calibrated score.
"""

from __future__ import annotations

import sys
import warnings
from dataclasses import dataclass

import numpy as np

from insitu.defaults import DEFAULT_TEMPLATE as PROMPT_TEMPLATE
from insitu.errors import ConfigError, InsituError
from insitu.models.base import TextEncoder
from insitu.scene.scene import Scene, as_float32, nonzero_cells, object_feature_sums


@dataclass(frozen=True)
class QueryConfig:
    template: str = PROMPT_TEMPLATE
    """Prompt template for the query and the negatives (the paper's single template)."""
    surgery: bool = True
    """Subtract the redundant similarity shared by all texts (CLIP Surgery)."""
    top_k: int = 10
    """Objects returned."""
    include_stuff: bool = False
    """Rank the room's structure (the floor, wall and ceiling classes) too. Other stuff
    objects (a surface segment named "rug" or "curtain") always rank like things: they are
    pieces of the room a query can be about."""
    prior_area_m2: float = 0.1
    """An object's score is shrunk towards the scene's mean as if it had this much more
    surface at that mean (in vertices at the scene's density, so it means the same at any
    voxel size): a scrap of a few hundred square centimetres needs far stronger evidence than
    a whole chair to rank first. In the demo room 13- and 27-voxel scraps named "bear" and
    "dog" outranked the cat for "cat" at 0.026 m² (20 vertices at 4 cm); at 0.1 m² the cat
    ranks first, and on eight other synthetic scenes search top-1 is the same (0.41)."""
    object_blend: float = 0.5
    """Share of a vertex's similarity taken from its object's pooled feature."""
    full_z: float = 3.0
    """Standardised similarity drawn at full relevance (1)."""
    label_blend: float = 0.5
    """Share of the standardised relevance taken from the scene's labels: each vertex's class
    (what the objects were named by pooled evidence, or the floor and walls found by
    geometry) scored by how close the query's text is to that class's prompt. A query that
    names a class then finds what the scene labelled so; a free text ("where can I sit")
    spreads over the classes near it."""
    max_label_z: float = 3.0
    """Largest standardised label evidence of a vertex. Standardised over the scene's
    vertices, a class few vertices carry stands out without bound: in the demo room a
    27-voxel scrap of a chair named "dog" ranked first for "a cat" at z 17 on its label alone
    (and one named "sink" for "bowl"). Capped at full relevance, a label counts as much as
    the features do at most."""

    def __post_init__(self) -> None:
        if "{}" not in self.template:
            raise ConfigError(f"template must contain '{{}}', got {self.template!r}")
        if not self.prior_area_m2 >= 0:
            raise ConfigError(f"prior_area_m2 must be >= 0, got {self.prior_area_m2}")
        if not self.max_label_z > 0:
            raise ConfigError(f"max_label_z must be > 0, got {self.max_label_z}")


@dataclass
class RankedObject:
    key: str
    label: str
    class_name: str
    score: float
    """Mean standardised similarity ``z`` over the object's vertices (shrunk towards the
    scene's mean, 0, by the size prior)."""
    relevance: float
    """The same on the heat map's [0, 1] scale."""
    name: str | None = None
    """The user's personal name for the object (set by :func:`insitu.spaces.search`)."""
    by_name: bool = False
    """Ranked first because the text names it (its personal name), not by its features."""

    def to_dict(self) -> dict:
        return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


HEAT_LOW_QUANTILE = 0.8
"""Share of the surface left uncoloured by the heat map (at least)."""
HEAT_HIGH_QUANTILE = 0.995
"""Share of the surface below the heat map's full colour (at most)."""


@dataclass
class QueryResult:
    text: str
    relevance: np.ndarray
    """(V,) float32 in [0, 1] per mesh vertex."""
    z: np.ndarray
    """(V,) float32 similarity standardised over the scene's vertices (NaN: no feature)."""
    objects: list[RankedObject]
    negatives: list[str]
    min_low: float = 1.0 / 3
    """The least relevance coloured (one standard deviation above typical at the default
    ``full_z``)."""

    def heat_range(self) -> tuple[float, float]:
        """The relevance drawn at the two ends of the heat map's colour ramp, from this
        query's own distribution: ``low`` is its 80th percentile (at least 1 / ``full_z``,
        one standard deviation above the typical surface), ``high`` its 99.5th (at least
        ``low`` + 0.1, at most 1). So the top fifth of the surface at most is coloured, and
        the best of it at full strength, whatever the encoder's similarity scale."""
        seen = self.relevance[np.isfinite(self.z)]
        if len(seen) == 0:
            return 1.0 / 3, 1.0
        # Both quantiles from one partition of the values (a millisecond of every search).
        q_low, q_high = np.quantile(seen, [HEAT_LOW_QUANTILE, HEAT_HIGH_QUANTILE])
        low = min(max(float(q_low), self.min_low), 0.9)
        high = min(max(float(q_high), low + 0.1), 1.0)
        return round(low, 4), round(high, 4)

    def heat_colors(self, base_rgb: np.ndarray) -> np.ndarray:
        """(V, 3) uint8: the heat map. Below :meth:`heat_range`'s ``low`` the mesh is a dim
        grey version of its colours (context that recedes); above it, turbo of the relevance
        stretched over ``low``..``high``, blended over that grey from 45 % (at ``low``) to
        fully opaque (at ``high`` and above)."""
        return heat_colors(self.relevance, base_rgb, *self.heat_range())

    def to_dict(self) -> dict:
        return {
            "text": self.text,
            "negatives": self.negatives,
            "objects": [o.to_dict() for o in self.objects],
        }


def heat_colors(relevance: np.ndarray, base_rgb: np.ndarray, low: float, high: float) -> np.ndarray:
    """(V, 3) uint8 heat colours of (V,) relevance over (V, 3) base colours, the ramp from
    ``low`` to ``high`` (see :meth:`QueryResult.heat_colors`; a live mesh's chunks are
    coloured with their search's range)."""
    relevance = np.asarray(relevance, dtype=np.float32)
    base = np.asarray(base_rgb, dtype=np.float32)[:, :3]
    luma = base @ np.array([0.299, 0.587, 0.114], np.float32)
    grey = np.repeat((40 + 0.5 * luma)[:, None], 3, axis=1)
    t = np.clip((relevance - low) / (high - low), 0, 1)
    lit = relevance >= low
    alpha = np.where(lit, 0.45 + 0.55 * t, 0.0)[:, None]
    out = (1 - alpha) * grey + alpha * turbo(t) * 255
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


class SceneSearch:
    """Search one scene; holds the scene's fp16 cell features and a text-embedding cache.

    Everything is numpy but the one product of the query's direction with the fp16 cell
    table: torch's fp16 kernels read the table about 20 times faster than numpy converts it,
    so the product runs in torch where ``use_torch`` says so (default: when torch is already
    imported, as in a server or after processing), and in numpy slices otherwise: a cold
    ``insitu query`` makes one product and never imports torch (2 s of its start).

    Example:
        >>> search = SceneSearch(scene, encoder)
        >>> result = search("things that might be dangerous to babies")
        >>> result.objects[0].key
        'knife:0'
    """

    def __init__(
        self,
        scene: Scene,
        encoder: TextEncoder,
        config: QueryConfig | None = None,
        *,
        text_cache: dict[str, np.ndarray] | None = None,
        use_torch: bool | None = None,
    ) -> None:
        if encoder.name != scene.encoder_name:
            raise InsituError(
                f"scene was fused with encoder {scene.encoder_name!r}; cannot search it with "
                f"{encoder.name!r} (different embedding spaces)"
            )
        self.scene = scene
        self.encoder = encoder
        self.config = config or QueryConfig()
        # The features stay fp16, as stored, and are scored once per cell (a row shared by
        # the vertices of a 2^3 cell of voxels at 2 cm), then gathered per vertex: the
        # product reads the cells' bytes, not a row per vertex (0.47 GB for a 2 cm room of
        # 615k vertices), and a stored scene's map is read in place, not copied.
        # Similarities differ from float32's by under 1e-4 (standardised: 0.004).
        self.features = _fp16_rows(scene.cell_features)
        self.vertex_cell = np.asarray(scene.vertex_cell, dtype=np.intp)
        self.has_feature, g = _nonzero_and_sum(self.features, self.vertex_cell)
        self.global_feature = g / max(float(np.linalg.norm(g)), 1e-12)
        self.use_torch = "torch" in sys.modules if use_torch is None else bool(use_torch)
        self.vertex_object = np.asarray(scene.vertex_object)
        self.object_features = _object_features(scene)  # (K + 1, D), row 0: no object
        self._text_cache: dict[str, np.ndarray] = {} if text_cache is None else text_cache
        """Prompt embeddings by text; shareable by searchers of one encoder and template (a
        live session's scene is built again as frames arrive, its texts stay embedded)."""
        self.negatives = list(scene.vocabulary.names)
        self.vertex_class = np.asarray(scene.vertex_class, dtype=np.int64)
        # The encoder's similarity scale, for spreading text-to-class similarities.
        self.text_temperature = float(getattr(encoder, "zero_shot_temperature", 0.01))
        self._class_prompts: np.ndarray | None = None
        """(C, D) the vocabulary's prompt embeddings, stacked on the first search that
        blends labels (the same every query)."""
        self._unranked = set() if self.config.include_stuff else _structure_classes(scene)
        """Classes whose stuff objects are not ranked (the room's structure)."""
        # Mesh vertices per square metre of surface (the surface band holds about one voxel
        # per voxel face of surface).
        n_voxels = max(len(scene.voxel_coords), 1)
        density = scene.mesh.n_vertices / (n_voxels * scene.voxel_size_m**2)
        self._prior_vertices = self.config.prior_area_m2 * density
        """The size prior of :meth:`_rank` in vertices (``prior_area_m2`` at this density)."""

    def embed(self, texts: list[str]) -> np.ndarray:
        """(N, D) float32 prompt embeddings, cached per text."""
        missing = [t for t in dict.fromkeys(texts) if t not in self._text_cache]
        if missing:
            emb = self.encoder.encode_text([self.config.template.format(t) for t in missing])
            for t, e in zip(missing, np.asarray(emb, dtype=np.float32), strict=True):
                self._text_cache[t] = e
        return np.stack([self._text_cache[t] for t in texts])

    def __call__(self, text: str) -> QueryResult:
        text = text.strip()
        if not text:
            raise ConfigError("query text is empty")
        negatives = [n for n in self.negatives if n.lower() != text.lower()]
        T = self.embed([text, *negatives])  # (1 + K, D)
        if self.config.surgery and len(negatives) > 0:
            w = _softmax(2 * (T @ self.global_feature))
            w = w / w.mean()
            Tw = w[:, None] * T
            direction = Tw[0] - Tw.mean(0)
        else:
            direction = T[0]
        cell_sim = _cell_scores(self.features, direction, self.use_torch)  # (M,): each once
        sim = cell_sim[self.vertex_cell]  # (V,)
        obj_sim = self.object_features @ direction  # (K + 1,)
        has_obj = self.vertex_object > 0
        a = self.config.object_blend
        sim = np.where(has_obj, (1 - a) * sim + a * obj_sim[self.vertex_object], sim)
        ok = self.has_feature
        sim = np.where(ok, sim, np.nan).astype(np.float32)
        mu = float(np.nanmean(sim)) if ok.any() else 0.0
        sd = float(np.nanstd(sim)) if ok.any() else 1.0
        z = (sim - mu) / max(sd, 1e-12)
        if self.config.label_blend > 0:
            z = self._with_labels(z, T[0], ok)
        z = z.astype(np.float32)
        relevance = np.where(ok, np.clip(z / self.config.full_z, 0, 1), 0).astype(np.float32)
        objects = self._rank(z, relevance)
        return QueryResult(text, relevance, z, objects, negatives, 1.0 / self.config.full_z)

    def _with_labels(self, z: np.ndarray, text_emb: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """``z`` blended with the standardised label evidence, standardised again."""
        if self._class_prompts is None:
            self._class_prompts = self.embed(list(self.scene.vocabulary.names))
        affinity = _softmax((self._class_prompts @ text_emb) / self.text_temperature)
        labelled = ok & (self.vertex_class >= 0)
        if not labelled.any():
            return z
        lab = np.where(labelled, affinity[np.maximum(self.vertex_class, 0)], 0.0)
        sd = float(lab[ok].std())
        if sd <= 1e-12:
            return z
        b = self.config.label_blend
        lz = np.minimum((lab - float(lab[ok].mean())) / sd, self.config.max_label_z)
        out = (1 - b) * z + b * lz
        out_sd = float(np.nanstd(out[ok]))
        return (out - float(np.nanmean(out[ok]))) / max(out_sd, 1e-12)

    def _rank(self, sim: np.ndarray, relevance: np.ndarray) -> list[RankedObject]:
        ok = np.isfinite(sim)
        n_obj = len(self.scene.objects) + 1
        sums = np.bincount(self.vertex_object[ok], weights=sim[ok], minlength=n_obj)
        rsum = np.bincount(self.vertex_object[ok], weights=relevance[ok], minlength=n_obj)
        counts = np.bincount(self.vertex_object[ok], minlength=n_obj)
        m = self._prior_vertices
        mu, mu_r = 0.0, float(relevance[ok].mean()) if ok.any() else 0.0
        ranked = []
        for o in self.scene.objects:
            n = counts[o.object_id]
            if n == 0 or (o.stuff and o.class_index in self._unranked):
                continue
            ranked.append(
                RankedObject(
                    key=o.key,
                    label=o.label,
                    class_name=o.class_name,
                    score=float((sums[o.object_id] + m * mu) / (n + m)),
                    relevance=float((rsum[o.object_id] + m * mu_r) / (n + m)),
                )
            )
        ranked.sort(key=lambda r: r.score, reverse=True)
        return ranked[: self.config.top_k]


def _structure_classes(scene: Scene) -> set[int]:
    """Vocabulary indices of the room's structure classes (floor, wall, ceiling and their
    COCO variants such as "wall-brick")."""
    from insitu.scene.structure import role_classes

    return {int(i) for classes in role_classes(scene.vocabulary).values() for i in classes}


def _object_features(scene: Scene) -> np.ndarray:
    """(K + 1, D) float32 object vectors, row 0 and objects without features zero: the unit
    mean feature of each object's surface voxels, averaged half and half with its
    object-centred views' feature where it has one (similarity is linear, so this is the
    mean of the two similarities)."""
    out = object_feature_sums(scene)
    out[0] = 0
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    views = scene.object_features
    if views is not None and len(views) == len(out):
        views = np.asarray(views, dtype=np.float32)
        viewed = (np.abs(views).sum(1) > 0)[:, None]
        out = np.where(viewed, 0.5 * (out + views), out)
    return out.astype(np.float32, copy=False)


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max())
    return e / e.sum()


CELL_SLICE = 1024
"""Cells converted from fp16 at a time by the numpy product (1.5 MB of float32 at 384-d:
the slice stays in the cache between its conversion and its product)."""


def _cell_scores(F: np.ndarray, direction: np.ndarray, use_torch: bool) -> np.ndarray:
    """(M,) float32 ``F @ direction`` of the (M, D) fp16 cell table: in torch's fp16 kernels
    (similarities within 1e-4 of float32's; standardised 0.004), or in numpy, a slice of
    cells converted to float32 at a time (no float32 copy of the table)."""
    if use_torch:
        import torch

        with warnings.catch_warnings():  # torch warns that a read-only map stays read-only
            warnings.filterwarnings("ignore", message=".*not writable.*", category=UserWarning)
            table = torch.from_numpy(F)
        return (table @ torch.from_numpy(direction).half()).float().numpy()
    out = np.empty(len(F), dtype=np.float32)
    buf = np.empty((min(CELL_SLICE, len(F)), F.shape[1]), dtype=np.float32)
    for i in range(0, len(F), CELL_SLICE):
        rows = as_float32(F[i : i + CELL_SLICE], out=buf[: min(CELL_SLICE, len(F) - i)])
        np.matmul(rows, direction, out=out[i : i + CELL_SLICE])
    return out


def turbo(x: np.ndarray) -> np.ndarray:
    """Google's turbo colour map, (N,) in [0, 1] -> (N, 3) RGB in [0, 1] (polynomial fit)."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0, 1)
    r = 0.13572138 + x * (
        4.61539260 + x * (-42.66032258 + x * (132.13108234 + x * (-152.94239396 + x * 59.28637943)))
    )
    g = 0.09140261 + x * (
        2.19418839 + x * (4.84296658 + x * (-14.18503333 + x * (4.27729857 + x * 2.82956604)))
    )
    b = 0.10667330 + x * (
        12.64194608 + x * (-60.58204836 + x * (110.36276771 + x * (-89.90310912 + x * 27.34824973)))
    )
    return np.clip(np.stack([r, g, b], axis=-1), 0, 1)


def _fp16_rows(a) -> np.ndarray:
    """(M, D) fp16 rows of a feature array, itself when it is fp16 already (in memory, or a
    stored scene's read-only memory map); other dtypes are copied as fp16.

    A stored scene's features are not copied: the copy and the map's pages read to make it
    were twice the features in memory (0.95 GB for a 2 cm room's 615k vertex rows), and the
    map's pages are the page cache's, which the system can take back from an idle server.
    The searcher only reads these rows (a product and sums), never writes them."""
    a = np.asarray(a)
    return a if a.dtype == np.float16 else np.array(a, dtype=np.float16)


def _nonzero_and_sum(F: np.ndarray, vertex_cell: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which vertices have a non-zero feature row of the fp16 cell table ``F`` (V,) and the
    float32 mean of their rows (D,), each cell's row counted once per vertex on it: the
    test on the bit patterns (-0 counts as 0), the weighted sum accumulated in float32 a
    slice of cells at a time (no float32 copy of ``F``)."""
    has_cell = nonzero_cells(F)
    per_cell = np.bincount(vertex_cell, minlength=len(F)).astype(np.float32)
    total = np.zeros(F.shape[1], dtype=np.float32)
    for i in range(0, len(F), CELL_SLICE):
        total += per_cell[i : i + CELL_SLICE] @ as_float32(F[i : i + CELL_SLICE])
    has = has_cell[vertex_cell]
    return has, total / max(int(has.sum()), 1)
