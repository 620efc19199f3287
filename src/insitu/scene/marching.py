"""Marching cubes directly over the sparse TSDF blocks (numba), one pass, welded by construction.

Each cell (the cube between voxel ``v`` and ``v + (1, 1, 1)``) reads its eight corners from its
block and the up to seven neighbouring blocks, so no dense copy of the volume is made and only
allocated blocks are visited. A vertex lives on a voxel edge and is owned by the edge's lower
voxel (one slot per voxel and axis; one more for a vertex exactly at the voxel), so
neighbouring cells and blocks share it without a weld.

The triangle table is generated here (:func:`triangle_table`) rather than copied: the surface
crossing each cube face is decided by that face's four signs alone, separating the inside
(negative) corners where a face is ambiguous, so the two cells sharing a face always agree and
the mesh has no cracks. Faces are oriented towards increasing values (free space, TSDF > 0).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from insitu.fusion.blockindex import HashBlockIndex, hash_find, pack_key


def _corner(i: int) -> np.ndarray:
    """Corner ``i`` of the unit cube: bit 0 is x, bit 1 y, bit 2 z."""
    return np.array([i & 1, (i >> 1) & 1, (i >> 2) & 1], dtype=np.float64)


EDGES = np.array(
    [(c, c | (1 << a), a) for a in range(3) for c in range(8) if not c & (1 << a)],
    dtype=np.int64,
)
"""(12, 3): the cube's edges as (lower corner, upper corner, axis)."""


def _edge_of(c0: int, c1: int) -> int:
    lo, hi = min(c0, c1), max(c0, c1)
    return int(np.flatnonzero((EDGES[:, 0] == lo) & (EDGES[:, 1] == hi))[0])


def _face_segments(inside: int, axis: int, side: int) -> list[tuple[int, int]]:
    """Directed (edge, edge) segments where the surface crosses one face of the cube."""
    u, v = [a for a in range(3) if a != axis]
    base = side << axis
    ring = [base, base | (1 << u), base | (1 << u) | (1 << v), base | (1 << v)]  # cyclic
    ins = [bool(inside >> c & 1) for c in ring]
    ring_edges = [_edge_of(ring[k], ring[(k + 1) % 4]) for k in range(4)]
    crossing = [k for k in range(4) if ins[k] != ins[(k + 1) % 4]]
    mid = {e: (_corner(EDGES[e, 0]) + _corner(EDGES[e, 1])) / 2 for e in ring_edges}
    pairs: list[tuple[int, int, np.ndarray]] = []
    if len(crossing) == 2:
        a, b = (ring_edges[k] for k in crossing)
        inner = np.mean([_corner(ring[k]) for k in range(4) if ins[k]], axis=0)
        outer = np.mean([_corner(ring[k]) for k in range(4) if not ins[k]], axis=0)
        pairs.append((a, b, inner - outer))
    elif len(crossing) == 4:  # ambiguous face: cut each inside corner off on its own
        for k in range(4):
            if ins[k]:
                a, b = ring_edges[(k - 1) % 4], ring_edges[k]
                pairs.append((a, b, _corner(ring[k]) - (mid[a] + mid[b]) / 2))
    normal = np.zeros(3)
    normal[axis] = 1.0 if side else -1.0  # out of the cube
    out = []
    for a, b, towards_inside in pairs:
        d = mid[b] - mid[a]
        # Walk each segment with the inside on the same hand (seen from outside the cube), so
        # the segments of one cell chain head to tail into loops of one orientation.
        if np.dot(np.cross(d, towards_inside), normal) > 0:
            a, b = b, a
        out.append((a, b))
    return out


def triangle_table() -> np.ndarray:
    """(256, 3 * T + 1) int64: per corner-sign case (bit i set: corner i is inside, value < 0),
    the edge triples of its triangles, -1 terminated; counter-clockwise seen from the
    outside (positive) side."""
    cases = []
    for inside in range(256):
        nxt: dict[int, int] = {}
        for axis in range(3):
            for side in range(2):
                for a, b in _face_segments(inside, axis, side):
                    nxt[a] = b
        tris: list[int] = []
        while nxt:
            start = min(nxt)
            loop = [start]
            while nxt[loop[-1]] != start:
                loop.append(nxt[loop[-1]])
            for e in loop:
                del nxt[e]
            for k in range(1, len(loop) - 1):  # a fan over the loop
                tris += [loop[0], loop[k], loop[k + 1]]
        cases.append(tris)
    width = max(len(t) for t in cases) + 1
    table = np.full((256, width), -1, dtype=np.int64)
    for i, t in enumerate(cases):
        table[i, : len(t)] = t
    return table


TABLE = triangle_table()


def triangle_corners(table: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(256, T) int64: per case and triangle of ``table``, the bit mask of the cube corners its
    three edges end at (a triangle is made only where all of them were observed)."""
    out = np.zeros((256, table.shape[1] // 3), dtype=np.int64)
    for case in range(256):
        for t in range(int(np.sum(table[case] >= 0)) // 3):
            for e in table[case, 3 * t : 3 * t + 3]:
                out[case, t] |= (1 << int(edges[e, 0])) | (1 << int(edges[e, 1]))
    return out


CORNERS = triangle_corners(TABLE, EDGES)


def neighbour_rows(coords: np.ndarray) -> np.ndarray:
    """(N, 8) rows of the blocks at offsets (bit 0: +x, bit 1: +y, bit 2: +z) from each of
    the (N, 3) block ``coords``; -1 where none (column 0: the block itself)."""
    coords = np.ascontiguousarray(coords, dtype=np.int64)
    index = HashBlockIndex(_pack(coords))
    return _neighbour_rows(coords, index.table_keys, index.table_vals)


@nb.njit(cache=True)
def _pack(coords):
    keys = np.empty(coords.shape[0], dtype=np.int64)
    for i in range(coords.shape[0]):
        keys[i] = pack_key(coords[i, 0], coords[i, 1], coords[i, 2])
    return keys


@nb.njit(cache=True)
def _neighbour_rows(coords, table_keys, table_vals):
    out = np.empty((coords.shape[0], 8), dtype=np.int64)
    for i in range(coords.shape[0]):
        for k in range(8):
            key = pack_key(
                coords[i, 0] + (k & 1), coords[i, 1] + ((k >> 1) & 1), coords[i, 2] + (k >> 2)
            )
            out[i, k] = hash_find(table_keys, table_vals, key)
    return out


@nb.njit(cache=True)
def march_blocks(
    coords, neighbours, bdim, tsdf_sum, weight, min_weight, color_sum, color_w, table, edges,
    corners, vertex_of,
):  # fmt: skip
    """Marching cubes at level 0 over every allocated block.

    Args:
        coords: (N, 3) int block coordinates.
        neighbours: (N, 8) rows of the blocks at offsets (bit 0: +x, bit 1: +y, bit 2: +z),
            -1 where not allocated (column 0 is the block itself).
        tsdf_sum, weight: (N, B^3) fused sums; a voxel is observed when weight > min_weight.
        color_sum, color_w: (N * B^3, 3) and (N * B^3,) colour sums, or empty (no colour).
        table, edges, corners: :data:`TABLE`, :data:`EDGES` and :data:`CORNERS`.
        vertex_of: (N * B^3 * 4,) int32 zeros: 1 + the vertex on each voxel's edge along each
            axis (slot 3: at the voxel itself), 0 for none. The caller's zeros are untouched
            pages (:func:`~insitu.memory.lazy_zeros`), so only the pages of blocks
            that hold surface are ever touched (a -1 fill here wrote 37 MB per mesh of a 2 cm
            kitchen: 103 ms a mesh, 87 without).

    Returns:
        vertices (V, 3) float32 in voxel units, faces (F, 3) int64, colours (V, 3) float32,
        and the number of triangles left out because they collapse (a voxel exactly at level
        0 is the vertex of each of its crossing edges): when it is not 0, some vertices may
        be used by no face. Triangles with a vertex on an edge that touches an unobserved
        voxel are skipped.
    """
    n = coords.shape[0]
    nvox = bdim * bdim * bdim
    P = bdim + 1  # a block's cells reach one voxel into the next blocks
    has_color = color_w.shape[0] > 0
    cap_v = 1024
    cap_f = 2048
    verts = np.empty((cap_v, 3), dtype=np.float32)
    cols = np.empty((cap_v, 3), dtype=np.float32)
    faces = np.empty((cap_f, 3), dtype=np.int64)
    n_v = 0
    n_f = 0
    n_collapsed = 0
    # The block's voxels and the next layer of its neighbours, padded to P^3: value (1 where
    # unobserved or not allocated, as free space), observed flag, and global flat index.
    pval = np.empty(P * P * P, dtype=np.float64)
    pobs = np.empty(P * P * P, dtype=np.bool_)
    pflat = np.empty(P * P * P, dtype=np.int64)
    pneg = np.empty(P * P * P, dtype=np.int64)
    corner_off = np.empty(8, dtype=np.int64)
    for c in range(8):
        corner_off[c] = ((c & 1) * P + ((c >> 1) & 1)) * P + ((c >> 2) & 1)
    val = np.empty(8, dtype=np.float64)
    tri = np.empty(3, dtype=np.int64)
    edge_vertex = np.empty(12, dtype=np.int64)  # the cell's vertices, by edge
    for b in range(n):
        n_neg = 0
        for x in range(P):
            for y in range(P):
                for z in range(P):
                    k = 0
                    lx, ly, lz = x, y, z
                    if lx == bdim:
                        lx = 0
                        k |= 1
                    if ly == bdim:
                        ly = 0
                        k |= 2
                    if lz == bdim:
                        lz = 0
                        k |= 4
                    p = (x * P + y) * P + z
                    r = neighbours[b, k]
                    if r < 0:
                        pval[p] = 1.0
                        pobs[p] = False
                        pflat[p] = -1
                        pneg[p] = 0
                        continue
                    loc = (lx * bdim + ly) * bdim + lz
                    w = weight[r, loc]
                    v = tsdf_sum[r, loc] / w if w > 0 else 1.0
                    pval[p] = v
                    pobs[p] = w > min_weight
                    pflat[p] = r * nvox + loc
                    pneg[p] = 1 if v < 0 else 0
                    n_neg += pneg[p]
        if n_neg == 0:
            continue
        for x in range(bdim):
            for y in range(bdim):
                # The cell's case, walking up z: its upper four corners become the next
                # cell's lower four.
                p = (x * P + y) * P
                upper = (
                    pneg[p]
                    | (pneg[p + P * P] << 1)
                    | (pneg[p + P] << 2)
                    | (pneg[p + P * P + P] << 3)
                )
                for z in range(bdim):
                    p0 = p + z
                    q = p0 + 1
                    lower = upper
                    upper = (
                        pneg[q]
                        | (pneg[q + P * P] << 1)
                        | (pneg[q + P] << 2)
                        | (pneg[q + P * P + P] << 3)
                    )
                    case = lower | (upper << 4)
                    if case == 0 or case == 255:
                        continue
                    observed = 0  # bit c: corner c observed
                    for c in range(8):
                        val[c] = pval[p0 + corner_off[c]]
                        if pobs[p0 + corner_off[c]]:
                            observed |= 1 << c
                    # Each edge's vertex is found (or made) once per cell, not once per
                    # triangle that uses it: the lookups were most of the kernel's time.
                    resolved = 0  # bit e: edge_vertex[e] is set
                    k = 0
                    while table[case, k] >= 0:
                        if corners[case, k // 3] & ~observed:
                            k += 3
                            continue
                        for j in range(3):
                            e = table[case, k + j]
                            if resolved & (1 << e):
                                tri[j] = edge_vertex[e]
                                continue
                            c0 = edges[e, 0]
                            c1 = edges[e, 1]
                            axis = edges[e, 2]
                            f0 = pflat[p0 + corner_off[c0]]
                            f1 = pflat[p0 + corner_off[c1]]
                            v0 = val[c0]
                            t = v0 / (v0 - val[c1])
                            # A voxel exactly at level 0 is one vertex for all its edges.
                            if t == 0.0:
                                slot = f0 * 4 + 3
                            elif t == 1.0:
                                slot = f1 * 4 + 3
                            else:
                                slot = f0 * 4 + axis
                            vid = vertex_of[slot] - 1
                            if vid < 0:
                                if n_v == cap_v:
                                    cap_v *= 2
                                    grown = np.empty((cap_v, 3), dtype=np.float32)
                                    grown[:n_v] = verts[:n_v]
                                    verts = grown
                                    grown = np.empty((cap_v, 3), dtype=np.float32)
                                    grown[:n_v] = cols[:n_v]
                                    cols = grown
                                verts[n_v, 0] = coords[b, 0] * bdim + x + (c0 & 1)
                                verts[n_v, 1] = coords[b, 1] * bdim + y + ((c0 >> 1) & 1)
                                verts[n_v, 2] = coords[b, 2] * bdim + z + ((c0 >> 2) & 1)
                                verts[n_v, axis] += t
                                w0 = 0.0
                                w1 = 0.0
                                if has_color:
                                    w0 = (1.0 - t) if color_w[f0] > 0 else 0.0
                                    w1 = t if color_w[f1] > 0 else 0.0
                                for ch in range(3):
                                    if w0 + w1 > 0:
                                        acc = 0.0
                                        if w0 > 0:
                                            acc += w0 * color_sum[f0, ch] / color_w[f0]
                                        if w1 > 0:
                                            acc += w1 * color_sum[f1, ch] / color_w[f1]
                                        cols[n_v, ch] = acc / (w0 + w1)
                                    else:  # no colour seen at either end: neutral grey
                                        cols[n_v, ch] = 200.0
                                vid = n_v
                                vertex_of[slot] = vid + 1
                                n_v += 1
                            edge_vertex[e] = vid
                            resolved |= 1 << e
                            tri[j] = vid
                        k += 3
                        if tri[0] == tri[1] or tri[1] == tri[2] or tri[0] == tri[2]:
                            n_collapsed += 1  # onto a voxel exactly at level 0
                            continue
                        if n_f == cap_f:
                            cap_f *= 2
                            grown_f = np.empty((cap_f, 3), dtype=np.int64)
                            grown_f[:n_f] = faces[:n_f]
                            faces = grown_f
                        faces[n_f, 0] = tri[0]
                        faces[n_f, 1] = tri[1]
                        faces[n_f, 2] = tri[2]
                        n_f += 1
    return verts[:n_v], faces[:n_f], cols[:n_v], n_collapsed
