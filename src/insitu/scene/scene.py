"""The scene record: mesh, per-vertex and per-surface-voxel arrays, objects."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from insitu.models.vocabulary import Vocabulary
from insitu.scene.mesh import Mesh

FEATURE = "feature"
"""Volume channel of fused vision-language features (D = the encoder's dim)."""
SEMANTIC = "semantic"
"""Volume channel of fused class probabilities (C = the vocabulary size)."""


@dataclass(eq=False)
class SceneObject:
    """One object: a connected set of surface voxels of one class (or all of a stuff class).

    Attributes:
        key: stable identifier, ``"<class>:<n>"`` (e.g. ``"chair:3"``).
        object_id: 1-based id used in the per-voxel / per-vertex / per-face object arrays.
        class_index: index into the scene's vocabulary.
        class_name: the class name.
        stuff: background class (wall, floor, ...): one object holds all its voxels.
        n_voxels: number of surface voxels.
        bbox_min, bbox_max: (3,) world-space bounds in metres.
        centroid: (3,) mean voxel position in metres.
        mean_color: (3,) mean RGB (0-255).
        score: mean probability of the class over the object's voxels.
        name: personal name given by the user (None until renamed).
        box: the upright box (about the scene's up direction, see
            :func:`insitu.scene.geometry.upright_box`): ``{"center", "size", "axes"}``;
            None in scenes written without an up direction.
    """

    key: str
    object_id: int
    class_index: int
    class_name: str
    stuff: bool
    n_voxels: int
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    centroid: np.ndarray
    mean_color: np.ndarray
    score: float
    name: str | None = None
    box: dict | None = None

    @property
    def size_m(self) -> np.ndarray:
        return self.bbox_max - self.bbox_min

    @property
    def label(self) -> str:
        return self.name or self.key

    def to_dict(self) -> dict:
        return {
            "key": self.key,
            "object_id": self.object_id,
            "class_index": self.class_index,
            "class_name": self.class_name,
            "stuff": self.stuff,
            "name": self.name,
            "n_voxels": self.n_voxels,
            "bbox_min": [round(float(v), 5) for v in self.bbox_min],
            "bbox_max": [round(float(v), 5) for v in self.bbox_max],
            "centroid": [round(float(v), 5) for v in self.centroid],
            "size_m": [round(float(v), 5) for v in self.size_m],
            "mean_color": [round(float(v), 1) for v in self.mean_color],
            "score": round(float(self.score), 5),
            **({"box": self.box} if self.box is not None else {}),
        }

    @staticmethod
    def from_dict(d: dict) -> SceneObject:
        return SceneObject(
            key=d["key"],
            object_id=int(d["object_id"]),
            class_index=int(d["class_index"]),
            class_name=d["class_name"],
            stuff=bool(d["stuff"]),
            n_voxels=int(d["n_voxels"]),
            bbox_min=np.array(d["bbox_min"]),
            bbox_max=np.array(d["bbox_max"]),
            centroid=np.array(d["centroid"]),
            mean_color=np.array(d["mean_color"]),
            score=float(d["score"]),
            name=d.get("name"),
            box=d.get("box"),
        )


def nonzero_cells(table) -> np.ndarray:
    """(M,) bool: which rows of an fp16 feature table are not all zero (-0 counts as 0), a
    slice at a time (no float copy of the table)."""
    bits = np.asarray(table).view(np.uint16)
    out = np.empty(len(bits), dtype=bool)
    for i in range(0, len(bits), 16384):
        out[i : i + 16384] = (bits[i : i + 16384] & np.uint16(0x7FFF)).any(axis=1)
    return out


_HALF_TO_SINGLE = np.float32(2.0**112)
"""A half's exponent and mantissa bits moved into a single's place read 2^-112 of its value
(zeros and subnormals alike): the factor that makes it exact."""


def as_float32(a, out: np.ndarray | None = None) -> np.ndarray:
    """``a.astype(np.float32)``; for fp16 ``a`` by integer arithmetic on the bits (sign
    extended, shifted into a single's place, rescaled by 2^112), about three times as fast
    as numpy's own fp16 cast, which is scalar on CPUs without AVX-512: a search then needs
    neither a float32 copy of the fp16 cell table nor torch's fp16 kernels, converting a
    slice of rows at a time. Finite values only (features are: infinities and NaN come out as
    large finite numbers). ``out``: an int32 or float32 array of ``a``'s shape to reuse."""
    a = np.asarray(a)
    if a.dtype != np.float16:
        return a.astype(np.float32)
    b = np.empty(a.shape, dtype=np.int32) if out is None else out.view(np.int32)
    np.copyto(b, a.view(np.int16), casting="unsafe")
    np.left_shift(b, 13, out=b)
    np.bitwise_and(b, np.int32(-0x70002000), out=b)  # 0x8FFFE000: sign, exponent, mantissa
    f = b.view(np.float32)
    np.multiply(f, _HALF_TO_SINGLE, out=f)
    return f


def object_feature_sums(scene: Scene) -> np.ndarray:
    """(K + 1, D) float32 sums of each object's surface-voxel features (row 0: voxels of no
    object): each (object, cell) pair's row once, times the voxels of that object on it,
    the fp16 cell rows taken as float32 a slice at a time rather than copied whole; a copy
    of ``scene.object_sums`` when it holds them."""
    n_obj = len(scene.objects) + 1
    table = np.asarray(scene.cell_features)
    kept = scene.object_sums
    if kept is not None and np.shape(kept) == (n_obj, table.shape[1]):
        return np.array(kept, dtype=np.float32)
    vo = np.asarray(scene.voxel_object, dtype=np.int64)
    cell = np.asarray(scene.voxel_cell, dtype=np.int64)
    # Sorted by object, then cell: a slice of pairs holds few objects.
    pairs, count = np.unique(vo * len(table) + cell, return_counts=True)
    pair_obj, pair_cell = pairs // len(table), pairs % len(table)
    weight = count.astype(np.float32)
    sums = np.zeros((n_obj, table.shape[1]), dtype=np.float32)
    step = 1024
    buf = np.empty((min(step, len(pairs)), table.shape[1]), dtype=np.float32)
    for i in range(0, len(pairs), step):
        n = min(step, len(pairs) - i)
        part = as_float32(table[pair_cell[i : i + n]], out=buf[:n])
        # The slice's few objects (pairs are sorted by object) as a weighted indicator
        # matrix: one BLAS product sums their rows.
        objects, local = np.unique(pair_obj[i : i + n], return_inverse=True)
        indicator = np.zeros((len(objects), n), dtype=np.float32)
        indicator[local, np.arange(n)] = weight[i : i + n]
        sums[objects] += indicator @ part
    return sums


def cells_of_rows(*tables: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """A cell table holding every row of ``tables`` as its own cell (after the zero row 0),
    and each table's (n,) int32 rows in it: for features that were never pooled by cell
    (scenes written per voxel and per vertex, tests). All-zero rows point at row 0."""
    dim = tables[0].shape[1]
    parts = [np.zeros((1, dim), np.float16)]
    indices, start = [], 1
    for t in tables:
        t = np.asarray(t, dtype=np.float16)
        idx = np.arange(start, start + len(t), dtype=np.int32)
        idx[~nonzero_cells(t)] = 0
        parts.append(t)
        indices.append(idx)
        start += len(t)
    return np.concatenate(parts), indices


def assign_keys(objects: list[SceneObject]) -> None:
    """Give ``objects`` their keys ``"<class>:<n>"``, numbered in list order within a class
    (objects are listed largest first, so ``chair:0`` is the largest chair)."""
    per_class: dict[str, int] = {}
    for o in objects:
        n = per_class.get(o.class_name, 0)
        o.key = f"{o.class_name}:{n}"
        per_class[o.class_name] = n + 1


@dataclass(eq=False)
class Scene:
    """A processed capture.

    Surface voxels are the observed voxels within one voxel of the fused surface; they carry
    fp16 features and class probabilities (computed in fp32) and are what objects, search and
    in-situ learning work on.

    Features are kept once per cell of the fused volume (its pooled rows, one per 2³ voxels
    at 2 cm): one table ``cell_features`` and, per surface voxel and per vertex, the index of
    its row (``voxel_cell``, ``vertex_cell``). What was never sampled points at a zero row
    (row 0 in scenes built per cell). A 2 cm room's 522k surface voxels and 615k vertices
    carried 0.87 GB of fp16 features one row each; its 157k cells carry 0.12 GB. Vertices
    take the feature, class and object of one surface voxel with a feature (the nearest
    corner of their voxel cell, else the nearest within two voxels): its cell's row, not a
    blend of their own.

    Attributes:
        mesh: the triangle mesh (world metres, vertex colours).
        voxel_coords: (N, 3) int32 integer voxel coordinates (centre = coords * voxel_size_m).
        cell_features: (M, D) float16 unit features, zero rows where never sampled (row 0
            in scenes built per cell).
        voxel_cell: (N,) int32 row of ``cell_features`` of each surface voxel.
        voxel_probs: (N, C) float16 class probabilities.
        voxel_class: (N,) int16 argmax class (-1 where never sampled).
        voxel_object: (N,) int32 object id (0 = none).
        voxel_color: (N, 3) uint8.
        vertex_cell: (V,) int32 row of ``cell_features``; vertex_class (V,) int16;
            vertex_object (V,) int32.
        face_object: (F,) int32 object id of each face (0 = none).
        objects: object records, by object id order.
        vocabulary: the classes of ``voxel_probs``.
        encoder_name: the embedding space of the features (queries must match it).
        up: the gravity-aligned up direction.
    """

    mesh: Mesh
    voxel_size_m: float
    voxel_coords: np.ndarray
    cell_features: np.ndarray
    voxel_cell: np.ndarray
    voxel_probs: np.ndarray
    voxel_class: np.ndarray
    voxel_object: np.ndarray
    voxel_color: np.ndarray
    vertex_cell: np.ndarray
    vertex_class: np.ndarray
    vertex_object: np.ndarray
    face_object: np.ndarray
    objects: list[SceneObject]
    vocabulary: Vocabulary
    encoder_name: str
    object_features: np.ndarray | None = None
    """(K + 1, D) float16 unit embedding of each object's best object-centred views (row =
    object id; zeros for row 0, stuff and objects never seen well); None when not computed."""
    up: np.ndarray | None = None
    """(3,) unit vector against gravity, estimated from the cameras and the surface (None in
    scenes written before it was recorded)."""
    meta: dict = field(default_factory=dict)
    object_sums: np.ndarray | None = None
    """(K + 1, D) float32 :func:`object_feature_sums` of these objects, kept with a stored
    version so that its first search does not read every cell to make them (50 ms at 2 cm);
    None when not computed. A copy with other objects (a merge) must drop it."""

    @property
    def feature_dim(self) -> int:
        return int(self.cell_features.shape[1])

    def voxel_features_at(self, rows) -> np.ndarray:
        """(n, D) fp16 features of the surface voxels ``rows`` (indices or a mask)."""
        return np.asarray(self.cell_features)[np.asarray(self.voxel_cell)[rows]]

    def vertex_features_at(self, rows) -> np.ndarray:
        """(n, D) fp16 features of the mesh vertices ``rows`` (indices or a mask)."""
        return np.asarray(self.cell_features)[np.asarray(self.vertex_cell)[rows]]

    @property
    def voxel_features(self) -> np.ndarray:
        """(N, D) fp16 feature of every surface voxel: a gathered copy, one row per voxel
        (the size the cells avoid: whole-scene readers use ``cell_features`` and
        ``voxel_cell``)."""
        return self.voxel_features_at(slice(None))

    @property
    def vertex_features(self) -> np.ndarray:
        """(V, D) fp16 feature of every vertex: a gathered copy (see :attr:`voxel_features`)."""
        return self.vertex_features_at(slice(None))

    def with_voxel_features(self, features: np.ndarray) -> Scene:
        """A copy of the scene whose surface voxels carry ``features`` (N, D), a row each
        (its vertices keep theirs): for edits of a few voxels' evidence, not whole scenes."""
        from dataclasses import replace

        table, (voxel_cell, vertex_cell) = cells_of_rows(features, self.vertex_features)
        return replace(self, cell_features=table, voxel_cell=voxel_cell, vertex_cell=vertex_cell)

    def has_feature(self, cells) -> np.ndarray:
        """(n,) bool: which of the rows ``cells`` of ``cell_features`` are not all zero."""
        return nonzero_cells(self.cell_features)[np.asarray(cells)]

    def object(self, key: str) -> SceneObject:
        from insitu.errors import NotFound

        for o in self.objects:
            if o.key == key:
                return o
        raise NotFound(f"no object {key!r} in this scene")

    def objects_where(
        self, *, class_name: str | None = None, things_only: bool = False, min_voxels: int = 0
    ) -> list[SceneObject]:
        """Inventory filter."""
        return [
            o
            for o in self.objects
            if (class_name is None or o.class_name == class_name)
            and not (things_only and o.stuff)
            and o.n_voxels >= min_voxels
        ]

    def object_mesh(self, key: str) -> Mesh:
        """The faces of one object as a standalone mesh."""
        obj = self.object(key)
        faces = self.mesh.faces[self.face_object == obj.object_id]
        used, inverse = np.unique(faces, return_inverse=True)
        return Mesh(self.mesh.vertices[used], inverse.reshape(-1, 3), self.mesh.colors[used])

    def class_names_present(self) -> list[str]:
        """Distinct class names of the scene's objects (the paper's query negatives)."""
        return sorted({o.class_name for o in self.objects})
