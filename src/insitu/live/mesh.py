"""The live mesh, in chunks: only the chunks a frame touched are meshed again, so a viewer
receives what changed (deltas), not the whole mesh every time.

A chunk is ``chunk_blocks``^3 blocks, aligned as :func:`insitu.scene.mesh.extract_mesh`
aligns its own chunks, so a chunk's mesh is the part of the full mesh inside it (without
the welding of vertices on chunk borders).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import torch

from insitu.capture.frame import Frame
from insitu.scene.mesh import Mesh, extract_mesh

_CORNERS = [np.array(d) for d in np.ndindex(2, 2, 2)]
_BIAS, _MASK = 1 << 20, (1 << 21) - 1


@dataclass
class ChunkMesh:
    key: tuple[int, int, int]
    revision: int
    """The mesh sequence number at which this chunk was last meshed."""
    mesh: Mesh


class _ChunkView:
    """The few blocks one chunk's meshing reads, copied out of the live volume (the duck
    type :func:`extract_mesh` reads: config, block coordinates, TSDF, weight, colour)."""

    class _Color:
        def __init__(self, mean: torch.Tensor, weight: torch.Tensor) -> None:
            self._mean, self._weight = mean, weight

        def mean(self, flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return self._mean[flat], self._weight[flat]

    def __init__(self, volume, rows: torch.Tensor) -> None:
        self.config, self.device = volume.config, torch.device("cpu")
        self.n_blocks = len(rows)
        self.n_voxels = self.n_blocks * volume.nvox
        self.block_coords = volume.block_coords[rows].cpu()
        self.weight = volume.weight[rows].cpu()
        self._tsdf = (volume.tsdf_sum[rows].cpu() / self.weight.clamp(min=1e-12)).where(
            self.weight > 0,
            torch.ones(()),
        )
        self.channels = {}
        if "color" in volume.channels:
            flat = rows[:, None] * volume.nvox + torch.arange(volume.nvox, device=rows.device)
            mean, w = volume.channels["color"].mean(flat.reshape(-1))
            self.channels["color"] = self._Color(mean.cpu(), w.cpu())

    def tsdf(self) -> torch.Tensor:
        return self._tsdf


class LiveMesh:
    """Chunk meshes of a live volume, remeshed where frames changed it.

    ``mark(frame)`` (after the frame is integrated) records the chunks its truncation band
    reaches; ``update()`` meshes those chunks again and returns the new sequence number. Both
    take ``lock``, the lock the volume is integrated under, only while they read it.
    """

    def __init__(self, volume, lock: threading.RLock, *, chunk_blocks: int = 4) -> None:
        self.volume, self.lock, self.chunk_blocks = volume, lock, chunk_blocks
        self.seq = 0
        self.chunks: dict[tuple[int, int, int], ChunkMesh] = {}
        self._dirty: set[tuple[int, int, int]] = set()
        self._guard = threading.Lock()

    def mark(self, frame: Frame, *, pixel_stride: int = 8) -> None:
        """Record the chunks ``frame`` changed: those its truncation band reaches, and the
        chunk before each where the band reaches a block on its near face (that block is
        the chunk before's shared layer)."""
        cfg = self.volume.config
        d = frame.depth[::pixel_stride, ::pixel_stride]
        v, u = np.nonzero(d > 0)
        if len(v) == 0:
            return
        z = d[v, u].astype(np.float64)
        K = frame.K_depth
        cam = np.stack(
            [
                (u * pixel_stride - K[0, 2]) / K[0, 0] * z,
                (v * pixel_stride - K[1, 2]) / K[1, 1] * z,
                z,
            ],
            axis=1,
        )
        T = frame.T_world_cam
        world = cam @ T[:3, :3].T + T[:3, 3]
        # A chunk is several blocks wide, so the corners of each point's reach suffice.
        reach = cfg.trunc_m * 1.25 + float(z.max()) * pixel_stride / min(K[0, 0], K[1, 1])
        chunk_m = self.chunk_blocks * cfg.block_m
        packed = []
        for corner in np.ndindex(2, 2, 2):
            offset = np.where(np.array(corner) == 1, reach, -(reach + cfg.block_m))
            c = np.floor((world + offset) / chunk_m).astype(np.int64) + _BIAS
            packed.append((c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2])  # sorts fast as one int
        keys = np.unique(np.concatenate(packed))
        xyz = np.stack([keys >> 42, (keys >> 21) & _MASK, keys & _MASK], axis=1) - _BIAS
        touched = {(int(x), int(y), int(z)) for x, y, z in xyz}
        with self._guard:
            self._dirty |= touched

    @property
    def pending(self) -> bool:
        return bool(self._dirty)

    def update(self) -> int:
        """Mesh the chunks changed since the last call; returns the sequence number."""
        with self._guard:
            dirty, self._dirty = self._dirty, set()
        if not dirty:
            return self.seq
        cb = self.chunk_blocks
        with self.lock:
            coords = self.volume.block_coords.cpu().numpy().astype(np.int64)
        chunk_of = np.floor_divide(coords, cb)
        seq = self.seq + 1
        for key in sorted(dirty):
            c = np.array(key)
            member = np.all(chunk_of == c, axis=1)
            for d in _CORNERS[1:]:  # the next chunks' near-face blocks: the shared layer
                member |= np.all(chunk_of == c + d, axis=1) & np.all(
                    (d == 0) | (coords - (c + d) * cb == 0), axis=1
                )
            rows = torch.as_tensor(np.flatnonzero(member), device=self.volume.device)
            if len(rows) == 0:
                continue
            with self.lock:
                view = _ChunkView(self.volume, rows)
            mesh = _inside(extract_mesh(view, chunk_blocks=cb), c, cb, self.volume.config)
            self.chunks[key] = ChunkMesh(key, seq, mesh)
        self.seq = seq
        return seq

    def since(self, seq: int) -> list[ChunkMesh]:
        """Chunks meshed after sequence number ``seq`` (0: all)."""
        return [c for c in self.chunks.values() if c.revision > seq]


def _inside(mesh: Mesh, chunk: np.ndarray, cb: int, config) -> Mesh:
    """The faces of ``mesh`` that belong to ``chunk`` (their centre strictly inside it):
    meshing a chunk's blocks also yields slivers in the chunks around it."""
    if mesh.n_faces == 0:
        return mesh
    S = cb * config.block_voxels
    v = mesh.vertices.astype(np.float64) / config.voxel_size_m - chunk * S
    centre = v[mesh.faces].mean(axis=1)
    keep = np.all((centre > 1e-4) & (centre < S - 1e-4), axis=1)
    faces = mesh.faces[keep]
    used = np.unique(faces)
    remap = np.full(mesh.n_vertices, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return Mesh(vertices=mesh.vertices[used], faces=remap[faces], colors=mesh.colors[used])
