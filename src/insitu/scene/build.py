"""From a fused volume to a :class:`Scene`: surface voxels, objects, per-vertex attributes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numba as nb
import numpy as np
import torch

from insitu.errors import ConfigError
from insitu.fusion.fp16 import from_half, nonzero_rows, normalize_rows_, to_half
from insitu.memory import trim_heap
from insitu.models.vocabulary import Vocabulary
from insitu.scene import calibrate as cal
from insitu.scene.geometry import surface_normals, up_direction, upright_box, voxel_edges
from insitu.scene.mesh import extract_mesh
from insitu.scene.objects import flood_objects, segment_objects
from insitu.scene.scene import FEATURE, SEMANTIC, Scene, assign_keys
from insitu.scene.segment import SegmentConfig
from insitu.scene.structure import StructureConfig, find_structure


@dataclass(frozen=True)
class SceneConfig:
    """How a volume becomes a scene."""

    min_object_voxels: int = 3
    """Connected components smaller than this are dropped (the paper: 3)."""
    min_object_area_m2: float = 0.02
    """Geometry-first objects smaller than this surface area are dropped (fragments)."""
    min_object_faces: int = 10
    """Objects whose mesh has fewer faces are dropped (the paper: 10)."""
    surface_band_voxels: float = 1.0
    """Observed voxels within this many voxels of the surface are surface voxels."""
    min_mesh_weight: float = 0.0
    """Voxels with at most this weight count as unobserved when meshing."""
    objects: str = "segments"
    """``segments``: geometry first (structure planes, over-segmentation, calibrated class
    per segment, same-class neighbours joined); ``flood``: the paper's per-voxel argmax and
    connected components (see :mod:`insitu.scene.objects`)."""
    calibrate: bool = True
    """Divide the scene's class prior out of the fused class probabilities
    (:mod:`insitu.scene.calibrate`)."""
    min_class_ratio: float = 1.5
    """A segment (or voxel) is named only if its best calibrated class is at least this many
    times the uniform probability; weaker evidence stays unlabelled."""
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    structure: StructureConfig = field(default_factory=StructureConfig)

    def __post_init__(self) -> None:
        if self.objects not in ("segments", "flood"):
            raise ConfigError(f"objects must be 'segments' or 'flood', got {self.objects!r}")
        if self.min_object_voxels < 1:
            raise ConfigError(f"min_object_voxels must be >= 1, got {self.min_object_voxels}")
        if not 0 < self.surface_band_voxels <= 5:
            raise ConfigError(
                f"surface_band_voxels must be in (0, 5], got {self.surface_band_voxels}"
            )


def build_scene(
    volume,
    vocabulary: Vocabulary,
    *,
    encoder_name: str,
    config: SceneConfig | None = None,
    release_volume: bool = False,
) -> Scene:
    """Mesh, surface voxels, objects and per-vertex arrays of a fused volume.

    The volume must have ``feature`` and ``semantic`` channels (see ``insitu.pipeline``).
    ``release_volume``: nothing will save or extend the volume afterwards: its feature and
    class rows (its largest arrays) as soon as the surface's are read
    (:meth:`~insitu.fusion.Volume.release_pooled`), its geometry and colour once the mesh,
    the normals and the surface colours are (:meth:`~insitu.fusion.Volume.release_geometry`),
    so that the objects, the per-vertex arrays and everything after them run without the
    volume in memory.
    """
    cfg = config or SceneConfig()
    for ch in (FEATURE, SEMANTIC):
        if ch not in volume.channels:
            raise ConfigError(f"volume has no {ch!r} channel (fuse with an encoder first)")
    if volume.channels[SEMANTIC].spec.width != len(vocabulary):
        raise ConfigError(
            f"volume's semantic channel has {volume.channels[SEMANTIC].spec.width} classes, "
            f"the vocabulary {len(vocabulary)}"
        )
    vs = volume.config.voxel_size_m
    band = cfg.surface_band_voxels / volume.config.trunc_voxels
    tsdf = volume.tsdf().reshape(-1)
    observed = volume.weight.reshape(-1) > 0
    flat = torch.nonzero(observed & (tsdf.abs() < band), as_tuple=True)[0]
    del tsdf, observed
    coords = volume.voxel_coords_of(flat).cpu().numpy().astype(np.int32)
    # Geometry and colour first: the mesh (the largest temporaries of this function) is
    # extracted and the volume's voxel arrays freed before the feature and class tables,
    # the widest arrays, are read.
    if "color" in volume.channels:
        col, _ = volume.channels["color"].mean(flat)
        voxel_color = col.clamp(0, 255).round().to(torch.uint8).cpu().numpy()
        del col
    else:
        voxel_color = np.full((len(flat), 3), 200, np.uint8)
    points = coords.astype(np.float64) * vs
    normals = surface_normals(volume, coords)
    has_views = bool(volume.view_down_sum.any())  # volumes written before the sums: none
    up = up_direction(normals, volume.view_down_sum if has_views else None)
    # The cameras' mean position bounds the floor (below) and the ceiling (above).
    camera = volume.view_origin_sum / max(volume.frames_integrated, 1) if has_views else None
    trim_heap()  # the TSDF tables of the surface and normals, before the mesh's
    mesh = extract_mesh(volume, min_weight=cfg.min_mesh_weight)
    if release_volume:
        volume.release_geometry()
    # Surface features stay fp16, as fused and as the scene keeps them: the widest arrays.
    feats_np = volume.channels[FEATURE].mean(flat, dtype=torch.float16)[0].cpu().numpy()
    normalize_rows_(feats_np.view(np.uint16))
    if release_volume:
        volume.release_pooled(FEATURE)
    probs, pw = volume.channels[SEMANTIC].mean(flat)
    probs /= probs.sum(1, keepdim=True).clamp(min=1e-12)
    probs_np = probs.cpu().numpy()
    probs_np[(pw <= 0).cpu().numpy()] = 0
    del probs
    if cfg.calibrate:  # in place: the float32 table once, not twice
        probs_np = cal.calibrate(probs_np, cal.class_prior(probs_np), out=probs_np)
    if release_volume:  # last, so that its heap trim takes the calibration's slices too
        volume.release_pooled(SEMANTIC)
    if cfg.objects == "segments":
        structure = find_structure(
            points, normals, up, voxel_size_m=vs, camera_centre=camera, config=cfg.structure
        )
        min_voxels = max(cfg.min_object_voxels, round(cfg.min_object_area_m2 / vs**2))
        voxel_object, voxel_class, objects = segment_objects(
            coords, points, normals, voxel_color, feats_np, probs_np, structure,
            voxel_edges(coords), vocabulary, vs,
            min_voxels=min_voxels, min_ratio=cfg.min_class_ratio, config=cfg.segment, up=up,
        )  # fmt: skip
    else:
        voxel_class = cal.confident_class(
            probs_np, min_ratio=cfg.min_class_ratio if cfg.calibrate else 0
        )
        voxel_class = np.where(probs_np.sum(1) > 0, voxel_class, -1).astype(np.int16)
        voxel_object, voxel_class, objects = flood_objects(
            coords, voxel_class, probs_np, voxel_color, vocabulary, vs, cfg.min_object_voxels
        )
    # The scene keeps the class probabilities as fp16; the float32 table is not read again.
    voxel_probs = probs_np.astype(np.float16)
    del probs_np
    trim_heap()  # the objects' temporaries, before the per-vertex arrays

    corner_idx, corner_w, corner_d = _vertex_sources(mesh.vertices / vs, coords, feats_np)
    vertex_index = _nearest_corner(corner_idx, corner_d)
    del corner_d  # (V, 8) float64: freed before the vertex features are allocated
    has = vertex_index >= 0
    vertex_class = np.where(has, voxel_class[np.maximum(vertex_index, 0)], -1).astype(np.int16)
    vertex_object = np.where(has, voxel_object[np.maximum(vertex_index, 0)], 0).astype(np.int32)
    vertex_features = np.empty((mesh.n_vertices, feats_np.shape[1]), dtype=np.float16)
    _blend_rows(corner_idx, corner_w, feats_np.view(np.uint16), vertex_features.view(np.uint16))
    face_object = _face_objects(mesh.faces, vertex_object)
    voxel_object, vertex_object, face_object, objects = _drop_small_meshes(
        voxel_object, vertex_object, face_object, objects, cfg.min_object_faces
    )
    _upright_boxes(objects, voxel_object, points, up)
    return Scene(
        mesh=mesh,
        voxel_size_m=vs,
        voxel_coords=coords,
        voxel_features=feats_np,
        voxel_probs=voxel_probs,
        up=up,
        voxel_class=voxel_class,
        voxel_object=voxel_object,
        voxel_color=voxel_color,
        vertex_features=vertex_features,
        vertex_class=vertex_class,
        vertex_object=vertex_object,
        face_object=face_object,
        objects=objects,
        vocabulary=vocabulary,
        encoder_name=encoder_name,
    )


def _vertex_sources(p: np.ndarray, coords: np.ndarray, feats: np.ndarray):
    """Which surface voxels each vertex takes its attributes from: the corners of its cell
    that carry a feature (trilinear weights), else the nearest such voxel within
    ``_REACH_VOXELS``. Feature, class and object all come from this one set, so a vertex
    with a class always has a feature too.

    Returns ``(idx (V, 8), weights (V, 8), distances (V, 8))`` with -1 for unused slots.
    """
    from scipy.spatial import cKDTree

    idx, w, dist = _corner_table(p, coords)
    has_feature = nonzero_rows(feats.view(np.uint16))
    idx = np.where((idx >= 0) & has_feature[np.maximum(idx, 0)], idx, -1)
    # A vertex on a corner without a feature has zero weight on every valid corner: those
    # then count equally.
    valid = idx >= 0
    stuck = valid.any(1) & (np.where(valid, w, 0).sum(1) <= 1e-6)
    w[stuck] = valid[stuck].astype(w.dtype)
    orphan = np.flatnonzero((idx < 0).all(1))
    sources = np.flatnonzero(has_feature)
    if len(orphan) and len(sources):
        d, j = cKDTree(coords[sources]).query(p[orphan], distance_upper_bound=_REACH_VOXELS)
        found = np.isfinite(d)
        rows = orphan[found]
        idx[rows] = -1
        idx[rows, 0] = sources[j[found]]
        w[rows] = 0
        w[rows, 0] = 1
        dist[rows, 0] = d[found]
    return idx, w, dist


_REACH_VOXELS = 2.0
"""A vertex farther than this (in voxels) from every surface voxel with a feature gets none."""


def _corner_table(p: np.ndarray, coords: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For continuous voxel-unit points (V, 3): the 8 integer voxel corners of each point's
    cell as indices into ``coords`` (V, 8; -1 where a corner is not a surface voxel), their
    trilinear weights (V, 8) and distances (V, 8)."""
    V = len(p)
    idx = np.full((V, 8), -1, dtype=np.int64)
    w = np.empty((V, 8), dtype=np.float32)
    dist = np.empty((V, 8), dtype=np.float64)
    offs = np.array(list(np.ndindex(2, 2, 2)))
    search = None
    if len(coords) and V:
        lo = coords.min(0).astype(np.int64) - 1
        dims = coords.max(0).astype(np.int64) - lo + 2

        def pack(c):
            c = np.clip(c - lo, 0, dims - 1)
            return (c[..., 0] * dims[1] + c[..., 1]) * dims[2] + c[..., 2]

        keys = pack(coords.astype(np.int64))
        order = np.argsort(keys)
        search = (lo, dims, pack, keys[order], order)
    # A slice of points at a time: the (V, 8, 3) corner, offset and weight tables of a 2 cm
    # room's 100k vertices were a dozen temporaries of 20 MB each.
    for k in range(0, V, _CORNER_SLICE):
        part = slice(k, k + _CORNER_SLICE)
        base = np.floor(p[part]).astype(np.int64)
        corners = base[:, None, :] + offs[None]
        frac = p[part] - base
        w[part] = np.prod(np.where(offs[None] == 1, frac[:, None, :], 1 - frac[:, None, :]), axis=2)
        dist[part] = np.linalg.norm(corners - p[part][:, None, :], axis=2)
        if search is not None:
            lo, dims, pack, sk, order = search
            inside = np.all((corners >= lo) & (corners < lo + dims), axis=2)
            q = pack(corners)
            pos = np.clip(np.searchsorted(sk, q), 0, len(sk) - 1)
            found = (sk[pos] == q) & inside
            idx[part] = np.where(found, order[pos], -1)
    return idx, w, dist


_CORNER_SLICE = 16384


def _nearest_corner(idx: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(V,) index of the nearest surface-voxel corner (-1 when none)."""
    d = np.where(idx >= 0, dist, np.inf)
    best = d.argmin(1)
    out = idx[np.arange(len(idx)), best]
    out[~np.isfinite(d.min(1))] = -1
    return out


@nb.njit(parallel=True, cache=True)
def _blend_rows(idx, w, F_bits, out_bits):
    """out[v] = normalize(sum_k w[v, k] * F[idx[v, k]]) over corners with idx >= 0 and a
    non-zero feature; F and out are fp16, as bits (float32 arithmetic, rounded once)."""
    V, K = idx.shape
    D = F_bits.shape[1]
    for v in nb.prange(V):
        acc = np.zeros(D, dtype=np.float32)
        for k in range(K):
            j = idx[v, k]
            if j < 0 or w[v, k] <= 0:
                continue
            for d in range(D):
                acc[d] += w[v, k] * from_half(F_bits[j, d])
        n = np.float32(0.0)
        for d in range(D):
            n += acc[d] * acc[d]
        inv = np.float32(1.0) / np.float32(np.sqrt(n)) if n > 0 else np.float32(0.0)
        for d in range(D):
            out_bits[v, d] = to_half(acc[d] * inv)


def _face_objects(faces: np.ndarray, vertex_object: np.ndarray) -> np.ndarray:
    """Object of each face: the id at least two of its vertices share, else its first's."""
    v = vertex_object[faces]
    out = np.where(v[:, 1] == v[:, 2], v[:, 1], v[:, 0])
    return out.astype(np.int32)


def _drop_small_meshes(voxel_object, vertex_object, face_object, objects, min_faces):
    """Drop objects with fewer than ``min_faces`` faces and renumber ids 1..K."""
    faces_per = np.bincount(face_object, minlength=len(objects) + 1)
    keep = [o for o in objects if faces_per[o.object_id] >= min_faces]
    remap = np.zeros(len(objects) + 1, dtype=np.int32)
    for new_id, o in enumerate(keep, 1):
        remap[o.object_id] = new_id
        o.object_id = new_id
    assign_keys(keep)
    return remap[voxel_object], remap[vertex_object], remap[face_object], keep


def _upright_boxes(objects, voxel_object: np.ndarray, points: np.ndarray, up: np.ndarray) -> None:
    """Give every object its box upright on ``up`` (from its surface voxels)."""
    order = np.argsort(voxel_object, kind="stable")
    ids = voxel_object[order]
    for o in objects:
        lo, hi = np.searchsorted(ids, [o.object_id, o.object_id + 1])
        if hi > lo:
            o.box = upright_box(points[order[lo:hi]], up)
