"""The live mesh, in chunks: only the chunks a frame touched are meshed again, so a viewer
receives what changed (deltas), not the whole mesh every time.

A chunk is ``chunk_blocks``^3 blocks; the changed chunks' blocks, with the near faces of the
chunks next to them, are meshed in one :func:`insitu.scene.mesh.extract_mesh` pass and its
faces split by the chunk their centre lies in, so a chunk's mesh is the part of the full
mesh inside it (vertices on chunk borders repeated in each chunk).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import torch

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
    type :func:`extract_mesh` reads: config, block coordinates, TSDF sums and weights, the
    colour channel's sums and weights)."""

    @dataclass
    class _Color:
        sum: torch.Tensor
        w: torch.Tensor

    def __init__(self, volume, rows: torch.Tensor) -> None:
        self.config, self.nvox = volume.config, volume.nvox
        self.n_blocks = len(rows)
        self.block_coords = volume.block_coords[rows].cpu()
        self.tsdf_sum = volume.tsdf_sum[rows].cpu()
        self.weight = volume.weight[rows].cpu()
        self.channels = {}
        if "color" in volume.channels:
            ch = volume.channels["color"]
            flat = rows[:, None] * volume.nvox + torch.arange(volume.nvox, device=rows.device)
            flat = flat.reshape(-1)
            self.channels["color"] = self._Color(ch.sum[flat].cpu(), ch.w[flat].cpu())


class LiveMesh:
    """Chunk meshes of a live volume, remeshed where frames changed it.

    ``update()`` finds the chunks whose weights changed since its last call, meshes them
    again and returns the new sequence number. It takes ``lock``, the lock the volume is
    integrated under, only while it reads the volume.
    """

    def __init__(self, volume, lock: threading.RLock, *, chunk_blocks: int = 4) -> None:
        self.volume, self.lock, self.chunk_blocks = volume, lock, chunk_blocks
        self.seq = 0
        self.chunks: dict[tuple[int, int, int], ChunkMesh] = {}
        self._weight_sums = np.zeros(0, dtype=np.float64)
        self.updates: list[tuple[int, float]] = []
        """(chunks meshed, seconds) of every update that meshed something."""

    def _changed_chunks(self) -> tuple[set[tuple[int, int, int]], np.ndarray]:
        """Chunks with a block whose weights changed since the last call (new blocks too),
        and the chunk before each where such a block sits on its chunk's near face (that
        block is the shared layer of the chunk before): exact, whatever allocated them.
        Also returns every block's coordinates."""
        with self.lock:
            sums = self.volume.weight.sum(dim=1).cpu().numpy().astype(np.float64)
            coords = self.volume.block_coords.cpu().numpy().astype(np.int64)
        old = self._weight_sums
        changed = np.ones(len(sums), dtype=bool)
        changed[: len(old)] = sums[: len(old)] != old
        self._weight_sums = sums
        blocks = coords[changed]
        if len(blocks) == 0:
            return set(), coords
        cb = self.chunk_blocks
        chunk = np.floor_divide(blocks, cb)
        keys = [chunk]
        for d in _CORNERS[1:]:
            at_face = np.all((d == 0) | (blocks - chunk * cb == 0), axis=1)
            keys.append(chunk[at_face] - d)
        packed = np.unique(_pack(np.concatenate(keys)))  # one int64 per key: a fast sort
        xyz = np.stack([packed >> 42, (packed >> 21) & _MASK, packed & _MASK], axis=1) - _BIAS
        return {(int(x), int(y), int(z)) for x, y, z in xyz}, coords

    def update(self) -> int:
        """Mesh the chunks changed since the last call; returns the sequence number.

        One marching-cubes pass over the changed chunks' blocks (and the next chunks' near
        faces, their shared layers), its faces then split by the chunk their centre is in."""
        t0 = time.perf_counter()
        dirty, coords = self._changed_chunks()
        if not dirty:
            return self.seq
        cb = self.chunk_blocks
        chunk_of = np.floor_divide(coords, cb)
        wanted = np.array(sorted(dirty), dtype=np.int64)
        member = _rows_in(chunk_of, wanted)
        for d in _CORNERS[1:]:  # the next chunks' near-face blocks: the shared layers
            near = np.all((d == 0) | (coords - chunk_of * cb == 0), axis=1)
            member |= near & _rows_in(chunk_of - d, wanted)
        rows = torch.as_tensor(np.flatnonzero(member), device=self.volume.device)
        seq = self.seq + 1
        if len(rows):
            with self.lock:
                view = _ChunkView(self.volume, rows)
            for key, mesh in _split(extract_mesh(view), cb, self.volume.config):
                if key in dirty:
                    self.chunks[key] = ChunkMesh(key, seq, mesh)
                    dirty.discard(key)
        for key in dirty:  # changed, and no surface left in it
            if key in self.chunks:
                self.chunks[key] = ChunkMesh(key, seq, _empty_mesh())
        self.seq = seq
        self.updates.append((len(wanted), time.perf_counter() - t0))
        return seq

    def since(self, seq: int) -> list[ChunkMesh]:
        """Chunks meshed after sequence number ``seq`` (0: all). Safe beside ``update``
        on another thread: the dict's values are copied in one step first."""
        return [c for c in list(self.chunks.values()) if c.revision > seq]


def _rows_in(keys: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """(N,) True where the (N, 3) ``keys`` row is one of the (M, 3) sorted ``wanted`` rows."""
    pk, pw = _pack(keys), _pack(wanted)
    return np.isin(pk, pw)


def _pack(c: np.ndarray) -> np.ndarray:
    c = c.astype(np.int64) + _BIAS
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def _empty_mesh() -> Mesh:
    return Mesh(
        np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8)
    )


def _split(mesh: Mesh, cb: int, config):
    """``(chunk key, the faces of mesh whose centre lies in that chunk)`` for every chunk."""
    if mesh.n_faces == 0:
        return
    S = cb * config.block_voxels
    v = mesh.vertices.astype(np.float64) / config.voxel_size_m
    keys = np.floor(v[mesh.faces].mean(axis=1) / S).astype(np.int64)
    packed = _pack(keys)
    order = np.argsort(packed, kind="stable")
    bounds = np.flatnonzero(np.diff(packed[order])) + 1
    for group in np.split(order, bounds):
        faces = mesh.faces[group]
        used = np.unique(faces)
        remap = np.full(mesh.n_vertices, -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        key = tuple(int(x) for x in keys[group[0]])
        yield key, Mesh(mesh.vertices[used], remap[faces], mesh.colors[used])
