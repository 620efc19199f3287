"""Triangle mesh from the sparse TSDF: marching cubes, vertex colours, PLY/GLB export.

The volume is meshed chunk by chunk (dense arrays of ``chunk_blocks * B + 1`` voxels per axis,
the extra layer shared with the next chunk), so memory follows surface area, not the scene's
bounding box. Vertices on shared chunk faces are welded afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import trimesh
from skimage.measure import marching_cubes
from tqdm import tqdm

from insitu.errors import InsituError

GLB_UP = (0.0, 1.0, 0.0)
"""Where up points in exported GLB (glTF's convention)."""
PLY_UP = (0.0, 0.0, 1.0)
"""Where up points in exported PLY."""


@dataclass(eq=False)
class Mesh:
    """A triangle mesh in world coordinates (metres).

    Attributes:
        vertices: (V, 3) float32 positions.
        faces: (F, 3) int64 vertex indices, counter-clockwise seen from outside (free space).
        colors: (V, 3) uint8 vertex colours.
        attributes: extra per-vertex arrays (features, class ids, object ids), first axis V.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    attributes: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def to_trimesh(self, colors: np.ndarray | None = None) -> trimesh.Trimesh:
        """A trimesh view (``colors`` overrides the vertex colours, RGB or RGBA uint8); the
        one-value-per-vertex :attr:`attributes` become its ``vertex_attributes``."""
        c = self.colors if colors is None else colors
        tm = trimesh.Trimesh(self.vertices, self.faces, vertex_colors=c, process=False)
        for name, values in self.attributes.items():
            values = np.asarray(values)
            if values.ndim == 1 and len(values) == self.n_vertices:
                tm.vertex_attributes[name] = values
        return tm

    def encode(
        self, fmt: str, colors: np.ndarray | None = None, *, up: np.ndarray | None = None
    ) -> bytes:
        """The mesh as ``glb`` or binary ``ply`` bytes, gravity-aligned when ``up`` is given.

        GLB follows glTF, +Y up: the vertices stay in world metres and the mesh's node
        carries the rotation ``R`` (``R @ up = +Y``). PLY has no node to carry it, so its
        vertices are rotated so that +Z is up (the convention of CloudCompare, PCL and
        Blender); its header comments give ``up`` and that rotation (``x_ply = R x_world``).
        Per-vertex attributes are PLY vertex properties ``<name>`` of their own type and GLB
        attributes ``_<name>`` as float32 (glTF has no 32-bit integer attributes; integers
        stay exact up to 2^24).
        """
        from insitu.scene.geometry import gravity_rotation

        fmt = fmt.lower()
        if fmt == "glb":
            T = np.eye(4)
            T[:3, :3] = gravity_rotation(up, GLB_UP)
            tm = self.to_trimesh(colors)
            for name, values in tm.vertex_attributes.items():
                tm.vertex_attributes[name] = np.asarray(values, dtype=np.float32)
            scene = trimesh.Scene()
            scene.add_geometry(tm, node_name="mesh", geom_name="mesh", transform=T)
            return scene.export(file_type="glb")
        if fmt == "ply":
            R = gravity_rotation(up, PLY_UP)
            tm = self.to_trimesh(colors)
            if up is not None:
                tm.vertices = np.asarray(self.vertices, np.float64) @ R.T
            data = tm.export(file_type="ply")
            lines = ply_up_comments(up, R) if up is not None else []
            comments = "".join(line + "\n" for line in lines)
            head = data.index(b"\n", data.index(b"format ")) + 1  # after the format line
            return data[:head] + comments.encode() + data[head:]
        raise InsituError(f"mesh export supports glb and ply, got {fmt!r}")

    def save(
        self, path: str | Path, colors: np.ndarray | None = None, *, up: np.ndarray | None = None
    ) -> Path:
        """Write ``.ply`` (binary) or ``.glb`` by the file suffix (see :meth:`encode`)."""
        path = Path(path)
        if path.suffix.lower() not in (".ply", ".glb"):
            raise InsituError(f"{path}: mesh export supports .ply and .glb")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(self.encode(path.suffix[1:], colors, up=up))
        return path


def ply_up_comments(up: np.ndarray, R: np.ndarray) -> list[str]:
    """PLY header comments naming the up direction and the world-to-file rotation."""
    return [
        "comment insitu: +z is up",
        "comment insitu up_world " + " ".join(f"{v:.6f}" for v in up),
        "comment insitu R_ply_world " + " ".join(f"{v:.6f}" for v in np.ravel(R)),
    ]


def extract_mesh(
    volume, *, min_weight: float = 0.0, chunk_blocks: int = 8, progress: bool = False
) -> Mesh:
    """Marching cubes at level 0 on the volume's TSDF.

    Faces whose vertices lie on an edge touching an unobserved voxel (weight <= ``min_weight``)
    are dropped, so no surface is invented at the border of what was seen. Vertex colours are
    trilinear interpolations of the fused colour over the observed voxels around each vertex.

    Args:
        volume: a :class:`insitu.fusion.Volume`.
        min_weight: voxels with at most this summed weight count as unobserved.
        chunk_blocks: blocks per chunk edge (memory vs. per-chunk overhead).
        progress: show a progress bar.
    """
    B = volume.config.block_voxels
    S = chunk_blocks * B  # voxels per chunk edge, plus one shared layer
    if volume.n_blocks == 0:
        return _empty()
    coords = volume.block_coords.cpu().numpy().astype(np.int64)
    tsdf = volume.tsdf().cpu().numpy()
    observed = (volume.weight > min_weight).cpu().numpy()
    has_color = "color" in volume.channels
    if has_color:
        flat = torch.arange(volume.n_voxels, device=volume.device)
        col, col_w = volume.channels["color"].mean(flat)
        color = col.cpu().numpy().reshape(volume.n_blocks, -1, 3)
        color_ok = (col_w > 0).cpu().numpy().reshape(volume.n_blocks, -1)
    local = np.stack(np.meshgrid(*[np.arange(B)] * 3, indexing="ij"), -1).reshape(-1, 3)

    # Every block belongs to its chunk, and to the chunk before it along each axis where it
    # sits at that chunk's far face (the shared layer).
    chunk_of = np.floor_divide(coords, chunk_blocks)
    members: list[tuple[np.ndarray, np.ndarray]] = []
    for d in np.ndindex(2, 2, 2):
        d = np.array(d)
        ok = np.all((d == 0) | (coords - chunk_of * chunk_blocks == 0), axis=1)
        members.append((chunk_of[ok] - d, np.flatnonzero(ok)))
    m_chunk = np.concatenate([m[0] for m in members])
    m_block = np.concatenate([m[1] for m in members])
    chunks, inverse = np.unique(m_chunk, axis=0, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(len(chunks) + 1))

    verts, faces, cols, n_verts = [], [], [], 0
    it = tqdm(range(len(chunks)), desc="mesh", unit="chunk", disable=not progress, leave=False)
    for c in it:
        blocks = m_block[order[bounds[c] : bounds[c + 1]]]
        origin = chunks[c] * S
        dst = (coords[blocks] * B - origin)[:, None, :] + local[None]  # (nb, B^3, 3)
        keep = np.all(dst <= S, axis=2)
        idx = dst[keep]
        T = np.ones((S + 1,) * 3, dtype=np.float32)
        O = np.zeros((S + 1,) * 3, dtype=bool)
        T[idx[:, 0], idx[:, 1], idx[:, 2]] = tsdf[blocks][keep]
        O[idx[:, 0], idx[:, 1], idx[:, 2]] = observed[blocks][keep]
        Tm = T[O]
        if Tm.size == 0 or Tm.min() >= 0 or Tm.max() <= 0:
            continue
        try:
            v, f, _, _ = marching_cubes(T, level=0.0, allow_degenerate=False)
        except (ValueError, RuntimeError):
            continue
        if len(f) == 0:
            continue
        good = _vertices_on_observed_edges(v, O)
        f = f[good[f].all(axis=1)]
        if len(f) == 0:
            continue
        used = np.unique(f)
        remap = np.full(len(v), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        v = v[used]
        f = remap[f]
        if has_color:
            C = np.zeros((S + 1,) * 3 + (3,), dtype=np.float32)
            CW = np.zeros((S + 1,) * 3, dtype=bool)
            C[idx[:, 0], idx[:, 1], idx[:, 2]] = color[blocks][keep]
            CW[idx[:, 0], idx[:, 1], idx[:, 2]] = color_ok[blocks][keep]
            cols.append(_trilinear(C, CW, v))
        verts.append(v + origin)
        faces.append(f + n_verts)
        n_verts += len(v)
    if not verts:
        return _empty()
    V = np.concatenate(verts)
    F = np.concatenate(faces)
    Ccat = np.concatenate(cols) if has_color else np.full((len(V), 3), 200.0)
    V, F, Ccat = _weld(V, F, Ccat, S)
    # marching_cubes orients faces towards increasing values: TSDF > 0 is free space, so the
    # winding already faces the camera side.
    return Mesh(
        vertices=(V * volume.config.voxel_size_m).astype(np.float32),
        faces=F.astype(np.int64),
        colors=np.clip(np.rint(Ccat), 0, 255).astype(np.uint8),
    )


def _empty() -> Mesh:
    return Mesh(
        np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8)
    )


def _vertices_on_observed_edges(v: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """True for vertices whose edge (the two voxels it interpolates between) is observed."""
    lo = np.floor(v + 1e-5).astype(np.int64)
    hi = np.ceil(v - 1e-5).astype(np.int64)
    top = np.array(observed.shape) - 1
    lo = np.clip(lo, 0, top)
    hi = np.clip(hi, 0, top)
    return observed[lo[:, 0], lo[:, 1], lo[:, 2]] & observed[hi[:, 0], hi[:, 1], hi[:, 2]]


def _trilinear(values: np.ndarray, ok: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Interpolate (X, Y, Z, C) ``values`` at points ``p`` (N, 3), over ``ok`` cells only."""
    top = np.array(ok.shape) - 1
    p0 = np.clip(np.floor(p).astype(np.int64), 0, top)
    frac = p - p0
    acc = np.zeros((len(p), values.shape[-1]), dtype=np.float64)
    wsum = np.zeros(len(p), dtype=np.float64)
    for corner in np.ndindex(2, 2, 2):
        c = np.array(corner)
        q = np.minimum(p0 + c, top)
        w = np.prod(np.where(c == 1, frac, 1 - frac), axis=1) * ok[q[:, 0], q[:, 1], q[:, 2]]
        acc += w[:, None] * values[q[:, 0], q[:, 1], q[:, 2]]
        wsum += w
    out = acc / np.maximum(wsum, 1e-12)[:, None]
    out[wsum <= 0] = 200.0  # no colour observed around this vertex: neutral grey
    return out


def _weld(V: np.ndarray, F: np.ndarray, C: np.ndarray, S: int):
    """Merge the duplicate vertices that neighbouring chunks create on their shared faces."""
    on_border = np.any(np.abs(V / S - np.rint(V / S)) * S < 1e-4, axis=1)
    border = np.flatnonzero(on_border)
    if len(border) == 0:
        return V, F, C
    q = np.rint(V[border] * 4096).astype(np.int64)
    _, first, inv = np.unique(q, axis=0, return_index=True, return_inverse=True)
    target = np.arange(len(V))
    target[border] = border[first[inv.reshape(-1)]]
    keep = target == np.arange(len(V))
    new_index = np.cumsum(keep) - 1
    F = new_index[target[F]]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    return V[keep], F, C[keep]
