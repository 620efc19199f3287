"""Triangle mesh from the sparse TSDF: marching cubes, vertex colours, PLY/GLB export.

Marching cubes runs over the allocated blocks themselves (:mod:`insitu.scene.marching`), so
time and memory follow the surface, not the scene's bounding box.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from insitu.errors import InsituError

if TYPE_CHECKING:  # trimesh (and networkx with it) loads only to export: tens of MB
    import trimesh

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
        import trimesh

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
            import trimesh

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


def extract_mesh(volume, *, min_weight: float = 0.0) -> Mesh:
    """Marching cubes at level 0 on the volume's TSDF (:mod:`insitu.scene.marching`).

    Faces whose vertices lie on an edge touching an unobserved voxel (weight <= ``min_weight``)
    are dropped, so no surface is invented at the border of what was seen. Vertex colours are
    interpolated from the fused colour of the edge's two voxels (those that saw colour; grey
    where neither did). Faces point towards free space (TSDF > 0), the camera side.

    Args:
        volume: a :class:`insitu.fusion.Volume` (any device; meshing runs on the CPU).
        min_weight: voxels with at most this summed weight count as unobserved.
    """
    # The numba kernels load here, not with the module: reading and searching a stored
    # scene (a cold `insitu query`) needs the Mesh, never marching cubes.
    from insitu.memory import lazy_zeros
    from insitu.scene.marching import CORNERS, EDGES, TABLE, march_blocks, neighbour_rows

    if volume.n_blocks == 0:
        return _empty()
    n, nvox = volume.n_blocks, volume.nvox
    coords = volume.block_coords.cpu().numpy().astype(np.int64)
    if "color" in volume.channels:
        ch = volume.channels["color"]
        color_sum, color_w = ch.sum[: n * nvox].cpu().numpy(), ch.w[: n * nvox].cpu().numpy()
    else:
        color_sum, color_w = np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    V, F, C, n_collapsed = march_blocks(
        coords,
        neighbour_rows(coords),
        volume.config.block_voxels,
        volume.tsdf_sum.cpu().numpy(),
        volume.weight.cpu().numpy(),
        float(min_weight),
        color_sum,
        color_w,
        TABLE,
        EDGES,
        CORNERS,
        lazy_zeros((n * nvox * 4,), np.int32),
    )
    if len(F) == 0:
        return _empty()
    if n_collapsed:  # the kernel left out triangles: drop the vertices only they used
        used = np.zeros(len(V), dtype=bool)
        used[F] = True
        if not used.all():
            remap = np.cumsum(used) - 1
            V, C, F = V[used], C[used], remap[F]
    return Mesh(
        vertices=V * np.float32(volume.config.voxel_size_m),
        faces=F,
        colors=np.clip(np.rint(C), 0, 255).astype(np.uint8),
    )


def _empty() -> Mesh:
    return Mesh(
        np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8)
    )
