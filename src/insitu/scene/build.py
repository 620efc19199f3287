"""From a fused volume to a :class:`Scene`: surface voxels, objects, per-vertex attributes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from insitu.errors import ConfigError
from insitu.fusion.fp16 import nonzero_rows, normalize_rows_
from insitu.memory import trim_heap
from insitu.models.vocabulary import Vocabulary
from insitu.scene import calibrate as cal
from insitu.scene.geometry import (
    surface_normals,
    up_direction,
    upright_box,
    vertex_sources,
    voxel_edges,
)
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
    # Surface features stay fp16, as fused and as the scene keeps them: once per cell of the
    # volume's pooled rows (a row per 2^3 voxels at 2 cm), not once per voxel and per vertex.
    cell_features, voxel_cell = _feature_cells(volume.channels[FEATURE], flat)
    normalize_rows_(cell_features.view(np.uint16))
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
            coords, points, normals, voxel_color, cell_features, probs_np, structure,
            voxel_edges(coords), vocabulary, vs,
            min_voxels=min_voxels, min_ratio=cfg.min_class_ratio, config=cfg.segment, up=up,
            feature_rows=voxel_cell,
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

    has_feature = nonzero_rows(cell_features.view(np.uint16))[voxel_cell]
    vertex_index = vertex_sources(mesh.vertices / vs, coords, has_feature)
    has = vertex_index >= 0
    vertex_class = np.where(has, voxel_class[np.maximum(vertex_index, 0)], -1).astype(np.int16)
    vertex_object = np.where(has, voxel_object[np.maximum(vertex_index, 0)], 0).astype(np.int32)
    vertex_cell = np.where(has, voxel_cell[np.maximum(vertex_index, 0)], 0).astype(np.int32)
    face_object = _face_objects(mesh.faces, vertex_object)
    voxel_object, vertex_object, face_object, objects = _drop_small_meshes(
        voxel_object, vertex_object, face_object, objects, cfg.min_object_faces
    )
    _upright_boxes(objects, voxel_object, points, up)
    return Scene(
        mesh=mesh,
        voxel_size_m=vs,
        voxel_coords=coords,
        cell_features=cell_features,
        voxel_cell=voxel_cell,
        voxel_probs=voxel_probs,
        up=up,
        voxel_class=voxel_class,
        voxel_object=voxel_object,
        voxel_color=voxel_color,
        vertex_cell=vertex_cell,
        vertex_class=vertex_class,
        vertex_object=vertex_object,
        face_object=face_object,
        objects=objects,
        vocabulary=vocabulary,
        encoder_name=encoder_name,
    )


def _feature_cells(channel, flat: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The feature rows of the surface voxels ``flat`` once per storage row of ``channel``
    (its cells): ``(table (M + 1, D) fp16, voxel_cell (N,) int32)``, row 0 of the table zeros
    (voxels never sampled point at it), the others in storage order."""
    rows = channel.rows_for(flat)
    if channel.w.numel():
        sampled = rows >= 0
        sampled &= channel.w[rows.clamp(min=0)] > 0
    else:  # nothing sampled yet
        sampled = torch.zeros(len(flat), dtype=torch.bool, device=rows.device)
    cells, inverse = torch.unique(rows[sampled], return_inverse=True)
    table = np.zeros((len(cells) + 1, channel.spec.width), dtype=np.float16)
    if channel.spec.pooled:
        # The fp16 means straight into the table, a slice at a time (not a whole-size copy
        # of it first).
        out, step = torch.from_numpy(table), 16384
        for i in range(0, len(cells), step):
            out[1 + i : 1 + i + step] = channel.means[cells[i : i + step]].cpu()
    else:  # a row per voxel: read through one voxel of each
        first = torch.full((len(cells),), len(flat), dtype=torch.int64, device=rows.device)
        first.scatter_reduce_(0, inverse, torch.nonzero(sampled, as_tuple=True)[0], reduce="amin")
        table[1:] = channel.mean(flat[first], dtype=torch.float16)[0].cpu().numpy()
    voxel_cell = np.zeros(len(flat), dtype=np.int32)
    voxel_cell[sampled.cpu().numpy()] = (inverse + 1).to(torch.int32).cpu().numpy()
    return table, voxel_cell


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
