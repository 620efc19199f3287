"""CPU integration kernels (numba). The torch twins in ``kernels_torch`` compute the same.

Why numba: on CPU the per-voxel work (project, sample, running average) is a few dozen flops
per voxel, and as a chain of torch ops it is dominated by allocating and re-reading large
temporaries; fused into one loop it runs 10-30x faster (see DESIGN.md).

Conventions: voxel (i, j, k) has its centre at ``(i, j, k) * voxel_size`` in world metres; block
``b`` holds voxels ``b * B + (0..B-1)`` per axis, flattened x-major (``v = (x*B + y)*B + z``).
Pixel (u, v) has its centre at integer coordinates (OpenCV convention).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from insitu.fusion.blockindex import hash_find, hash_insert, pack_key
from insitu.fusion.fp16 import from_half, to_half

# Status codes of allocate_blocks.
OK, NEED_BLOCKS, NEED_TABLE = 0, 1, 2
RECENT_KEYS = 1024
"""Entries of allocate_blocks' direct-mapped memory of the keys it handled (a power of 2)."""


@nb.njit(cache=True)
def allocate_blocks(
    depth,
    fx,
    fy,
    cx,
    cy,
    T_world_cam,
    pixel_stride,
    trunc_m,
    block_m,
    table_keys,
    table_vals,
    block_keys,
    n_blocks,
    stamp,
    frame_id,
    touched,
):
    """Allocate every block within the truncation band of ``depth``; list the touched ones.

    Each sampled pixel's surface point claims the blocks overlapping a cube around it whose
    half-size covers the truncation band plus the gap to the next sampled pixel.

    Returns:
        (status, n_blocks, n_touched). status NEED_BLOCKS / NEED_TABLE: block arrays or hash
        table are full; the caller grows them and calls again with a new ``frame_id``.
    """
    h, w = depth.shape
    n_touched = 0
    table_cap = table_keys.shape[0]
    block_cap = block_keys.shape[0]
    # Keys this call already handled, direct-mapped by their low bits: neighbouring pixels
    # claim mostly the same blocks, and this check costs less than a probe of the table
    # (at 2 cm, 1.3 -> 0.8 ms of a RedKitchen frame).
    recent = np.full(RECENT_KEYS, np.int64(-2))
    for v in range(0, h, pixel_stride):
        for u in range(0, w, pixel_stride):
            z = depth[v, u]
            if z <= 0.0:
                continue
            x = (u - cx) / fx * z
            y = (v - cy) / fy * z
            px = (
                T_world_cam[0, 0] * x
                + T_world_cam[0, 1] * y
                + T_world_cam[0, 2] * z
                + T_world_cam[0, 3]
            )
            py = (
                T_world_cam[1, 0] * x
                + T_world_cam[1, 1] * y
                + T_world_cam[1, 2] * z
                + T_world_cam[1, 3]
            )
            pz = (
                T_world_cam[2, 0] * x
                + T_world_cam[2, 1] * y
                + T_world_cam[2, 2] * z
                + T_world_cam[2, 3]
            )
            # Ray slant makes the band longer than trunc in world units; sparse pixel sampling
            # leaves a lateral gap of stride * z / f between claimed points.
            r = trunc_m * 1.25 + pixel_stride * z / min(fx, fy)
            x0 = int(math.floor((px - r) / block_m))
            x1 = int(math.floor((px + r) / block_m))
            y0 = int(math.floor((py - r) / block_m))
            y1 = int(math.floor((py + r) / block_m))
            z0 = int(math.floor((pz - r) / block_m))
            z1 = int(math.floor((pz + r) / block_m))
            for bx in range(x0, x1 + 1):
                for by in range(y0, y1 + 1):
                    for bz in range(z0, z1 + 1):
                        key = pack_key(bx, by, bz)
                        slot = ((bx * 7 + by) * 31 + bz) & (RECENT_KEYS - 1)
                        if recent[slot] == key:
                            continue
                        recent[slot] = key
                        row = hash_find(table_keys, table_vals, key)
                        if row < 0:
                            if n_blocks >= block_cap:
                                return NEED_BLOCKS, n_blocks, n_touched
                            if 2 * (n_blocks + 1) > table_cap:
                                return NEED_TABLE, n_blocks, n_touched
                            row = n_blocks
                            hash_insert(table_keys, table_vals, key, row)
                            block_keys[row] = key
                            n_blocks += 1
                        if stamp[row] != frame_id:
                            stamp[row] = frame_id
                            touched[n_touched] = row
                            n_touched += 1
    return OK, n_blocks, n_touched


@nb.njit(parallel=True, cache=True, error_model="numpy")
def integrate_tsdf(
    touched,
    n_touched,
    block_coords,
    bdim,
    voxel_m,
    depth,
    K_depth,
    T_cam_world,
    trunc_m,
    K_color,
    T_color_depth,
    view_w,
    tsdf_sum,
    weight,
    rgb,
    color_sum,
    color_w,
    band_max_sdf,
    band_flat,
    band_uv,
    band_w,
    band_count,
    band_sdf,
):
    """Running-average TSDF update of every voxel of the touched blocks, and of their colour.

    ``view_w`` is an (h, w) per-pixel weight image, or empty for weight 1 everywhere.

    Colour: every voxel within the truncation band adds the bilinear sample of ``rgb`` (H, W, 3)
    uint8 at its colour-camera projection to the dense channel ``color_sum`` (flat voxel, 3) /
    ``color_w`` (what :func:`accumulate_channel` would add from the band; ``rgb`` empty: no
    colour channel).

    Band: voxels within ``band_max_sdf`` metres of this frame's surface (what the map channels
    sample; 0: none) are listed, per touched block ``t``, in
    ``band_*[t * B^3 : t * B^3 + band_count[t]]`` (flat voxel index, colour-camera pixel
    position and depth (u, v, z), view weight, signed distance in metres), which the channel
    kernels then consume.
    """
    h, w = depth.shape
    nvox = bdim * bdim * bdim
    fx, fy, cx, cy = K_depth[0, 0], K_depth[1, 1], K_depth[0, 2], K_depth[1, 2]
    fxc, fyc, cxc, cyc = K_color[0, 0], K_color[1, 1], K_color[0, 2], K_color[1, 2]
    R, C = T_cam_world, T_color_depth
    weighted = view_w.shape[0] > 0
    has_color = rgb.shape[0] > 0
    H, W = rgb.shape[0], rgb.shape[1]
    for t in nb.prange(n_touched):
        b = touched[t]
        base = t * nvox
        cnt = 0
        for ix in range(bdim):
            wx = (block_coords[b, 0] * bdim + ix) * voxel_m
            ax = R[0, 0] * wx + R[0, 3]
            ay = R[1, 0] * wx + R[1, 3]
            az = R[2, 0] * wx + R[2, 3]
            for iy in range(bdim):
                wy = (block_coords[b, 1] * bdim + iy) * voxel_m
                bx = ax + R[0, 1] * wy
                by = ay + R[1, 1] * wy
                bz = az + R[2, 1] * wy
                for iz in range(bdim):
                    wz = (block_coords[b, 2] * bdim + iz) * voxel_m
                    z = bz + R[2, 2] * wz
                    if z <= 1e-6:
                        continue
                    x = bx + R[0, 2] * wz
                    y = by + R[1, 2] * wz
                    u = int(math.floor(fx * x / z + cx + 0.5))
                    v = int(math.floor(fy * y / z + cy + 0.5))
                    if u < 0 or u >= w or v < 0 or v >= h:
                        continue
                    d = depth[v, u]
                    if d <= 0.0:
                        continue
                    sdf = d - z
                    if sdf < -trunc_m:
                        continue
                    i = (ix * bdim + iy) * bdim + iz
                    wv = view_w[v, u] if weighted else 1.0
                    if wv <= 0.0:
                        continue
                    tsdf_sum[b, i] += wv * min(1.0, sdf / trunc_m)
                    weight[b, i] += wv
                    if sdf >= trunc_m:
                        continue
                    zc = C[2, 0] * x + C[2, 1] * y + C[2, 2] * z + C[2, 3]
                    if zc <= 1e-6:
                        continue
                    xc = C[0, 0] * x + C[0, 1] * y + C[0, 2] * z + C[0, 3]
                    yc = C[1, 0] * x + C[1, 1] * y + C[1, 2] * z + C[1, 3]
                    # float32, as the band stores them (the same samples either way)
                    uc = np.float32(fxc * xc / zc + cxc)
                    vc = np.float32(fyc * yc / zc + cyc)
                    f = np.int64(b) * nvox + i
                    if has_color:
                        _add_color(rgb, uc, vc, W, H, wv, color_sum, color_w, f)
                    if abs(sdf) >= band_max_sdf:
                        continue
                    e = base + cnt
                    band_flat[e] = f
                    band_uv[e, 0] = uc
                    band_uv[e, 1] = vc
                    band_uv[e, 2] = zc
                    band_w[e] = wv
                    band_sdf[e] = sdf
                    cnt += 1
        band_count[t] = cnt


@nb.njit(inline="always", cache=True)
def _add_color(rgb, u, v, W, H, wv, color_sum, color_w, f):
    """Bilinear colour at pixel position (u, v), weighted by ``wv``, into flat voxel ``f``
    (the arithmetic of :func:`accumulate_channel` on a map whose cells are the pixels)."""
    if u < -0.5 or v < -0.5 or u > W - 0.5 or v > H - 0.5:
        return
    i0, fy = _pixel_pos(H, v)
    j0, fx = _pixel_pos(W, u)
    i1 = min(i0 + 1, H - 1)
    j1 = min(j0 + 1, W - 1)
    w00 = (1 - fy) * (1 - fx)
    w01 = (1 - fy) * fx
    w10 = fy * (1 - fx)
    w11 = fy * fx
    for c in range(3):
        s = (
            w00 * rgb[i0, j0, c]
            + w01 * rgb[i0, j1, c]
            + w10 * rgb[i1, j0, c]
            + w11 * rgb[i1, j1, c]
        )
        color_sum[f, c] += wv * s
    color_w[f] += wv


@nb.njit(inline="always", cache=True)
def _pixel_pos(n, p):
    """:func:`_grid_pos` on the grid of pixel centres 0, 1, ..., n - 1."""
    if n == 1 or p <= 0.0:
        return 0, 0.0
    if p >= n - 1:
        return n - 2, 1.0
    q = np.float64(p)
    i = min(int(q), n - 2)
    return i, q - i


@nb.njit(inline="always", cache=True)
def _grid_pos(g, g0, step, p):
    """Index i and fraction f with p = g[i] + f * (g[i+1] - g[i]), clamped to the grid.

    ``step > 0`` marks an evenly spaced grid (direct arithmetic instead of a binary search).
    """
    n = g.shape[0]
    if n == 1 or p <= g[0]:
        return 0, 0.0
    if p >= g[n - 1]:
        return n - 2, 1.0
    if step > 0:
        q = (p - g0) / step
        i = min(int(q), n - 2)
        return i, q - i
    i = np.searchsorted(g, p, side="right") - 1
    return i, (p - g[i]) / (g[i + 1] - g[i])


@nb.njit(cache=True)
def count_new_slots(band_flat, band_count, band_sdf, max_sdf, nvox, slots):
    """How many band voxels within ``max_sdf`` of the surface have no row yet (an upper
    bound: a voxel listed twice counts twice)."""
    n = 0
    for t in range(band_count.shape[0]):
        for k in range(band_count[t]):
            e = t * nvox + k
            if abs(band_sdf[e]) < max_sdf and slots[band_flat[e]] < 0:
                n += 1
    return n


@nb.njit(cache=True)
def assign_slots(
    band_flat, band_count, band_sdf, max_sdf, nvox, slots, n_rows, row_cap, block, cell
):
    """Give every band voxel within ``max_sdf`` of the surface without a row of a pooled
    channel the next free row: one row per cell of ``cell^3`` voxels (aligned within the
    block of ``block^3``), given to every voxel of the cell at once.

    Returns the new row count, or -1 when more than ``row_cap`` rows would be needed.
    """
    for t in range(band_count.shape[0]):
        for k in range(band_count[t]):
            e = t * nvox + k
            if abs(band_sdf[e]) >= max_sdf:
                continue
            f = band_flat[e]
            if slots[f] < 0:
                if n_rows >= row_cap:
                    return -1
                if cell == 1:
                    slots[f] = n_rows
                else:
                    _fill_cell(slots, f, nvox, block, cell, n_rows)
                n_rows += 1
    return n_rows


@nb.njit(inline="always", cache=True)
def _fill_cell(slots, f, nvox, block, cell, row):
    """Point every voxel of flat voxel ``f``'s cell at ``row``."""
    base = f - f % nvox
    local = f % nvox
    mask = ~(cell - 1)
    x = (local // (block * block)) & mask
    y = ((local // block) % block) & mask
    z = (local % block) & mask
    for dx in range(cell):
        for dy in range(cell):
            for dz in range(cell):
                slots[base + ((x + dx) * block + y + dy) * block + z + dz] = row


@nb.njit(parallel=True, cache=True, error_model="numpy")
def accumulate_channel(
    band_flat,
    band_uv,
    band_w,
    band_count,
    band_sdf,
    max_sdf,
    nvox,
    gx,
    gy,
    width,
    height,
    values,
    cell_depth,
    depth_tol_m,
    depth_tol_per_m,
    ch_sum,
    ch_w,
):
    """Add bilinear samples of a (h, w, C) map at each band voxel's projection into a dense
    channel's float32 sums: row = flat voxel index.

    ``values`` may be any numeric dtype (uint8 colour, float features); the map's cells lie at
    ``(gx[j], gy[i])`` in a ``width x height`` colour image. Projections outside the image
    are skipped.

    Depth-consistent sampling: ``cell_depth`` (h, w) is the depth seen at each cell (empty:
    no check). Only band voxels within ``max_sdf`` metres of this frame's surface are sampled.
    A cell whose depth differs from the voxel's by more than
    ``depth_tol_m + depth_tol_per_m * z`` saw another surface (the voxel is occluded there or
    lies across a depth edge): it is left out and the other corners are renormalised, so
    features of a chair do not bleed onto the wall behind it.
    """
    C = values.shape[2]
    sx = _uniform_step(gx)
    sy = _uniform_step(gy)
    for t in nb.prange(band_count.shape[0]):
        for k in range(band_count[t]):
            e = t * nvox + k
            ok, i0, i1, j0, j1, w00, w01, w10, w11 = _corners(
                e, band_uv, band_sdf, max_sdf, gx, gy, sx, sy, width, height,
                cell_depth, depth_tol_m, depth_tol_per_m,
            )  # fmt: skip
            if not ok:
                continue
            row = band_flat[e]
            wv = band_w[e]
            for c in range(C):
                s = (
                    w00 * values[i0, j0, c]
                    + w01 * values[i0, j1, c]
                    + w10 * values[i1, j0, c]
                    + w11 * values[i1, j1, c]
                )
                ch_sum[row, c] += wv * s
            ch_w[row] += wv


@nb.njit(parallel=True, cache=True, error_model="numpy")
def accumulate_channel_means(
    band_flat,
    band_uv,
    band_w,
    band_count,
    band_sdf,
    max_sdf,
    nvox,
    gx,
    gy,
    width,
    height,
    values,
    cell_depth,
    depth_tol_m,
    depth_tol_per_m,
    slots,
    mean_bits,
    ch_w,
):
    """The same samples as :func:`accumulate_channel`, folded into a pooled channel's fp16
    running means: ``m += w / (W + w) * (sample - m)`` in float32, stored rounded to fp16.

    ``slots`` maps flat voxel -> row (every sampled band voxel has one); ``mean_bits`` are the
    means' fp16 bit patterns (rows, C) uint16 (:mod:`insitu.fusion.fp16`). Rows never race:
    a row belongs to one cell, a cell lies within one block, and one thread runs a block.
    """
    C = values.shape[2]
    sx = _uniform_step(gx)
    sy = _uniform_step(gy)
    for t in nb.prange(band_count.shape[0]):
        for k in range(band_count[t]):
            e = t * nvox + k
            ok, i0, i1, j0, j1, w00, w01, w10, w11 = _corners(
                e, band_uv, band_sdf, max_sdf, gx, gy, sx, sy, width, height,
                cell_depth, depth_tol_m, depth_tol_per_m,
            )  # fmt: skip
            if not ok:
                continue
            row = slots[band_flat[e]]
            wv = band_w[e]
            total = ch_w[row] + wv
            ch_w[row] = total
            a = np.float32(wv / total)
            for c in range(C):
                s = (
                    w00 * values[i0, j0, c]
                    + w01 * values[i0, j1, c]
                    + w10 * values[i1, j0, c]
                    + w11 * values[i1, j1, c]
                )
                m = from_half(mean_bits[row, c])
                mean_bits[row, c] = to_half(m + a * (np.float32(s) - m))


@nb.njit(inline="always", cache=True)
def _corners(
    e, band_uv, band_sdf, max_sdf, gx, gy, sx, sy, width, height,
    cell_depth, depth_tol_m, depth_tol_per_m,
):  # fmt: skip
    """Whether band entry ``e`` is sampled, its map cell corners (i0, i1, j0, j1) and their
    bilinear weights (w00, w01, w10, w11), depth-consistent corners only (renormalised)."""
    if abs(band_sdf[e]) >= max_sdf:
        return False, 0, 0, 0, 0, 0.0, 0.0, 0.0, 0.0
    u = band_uv[e, 0]
    v = band_uv[e, 1]
    if u < -0.5 or v < -0.5 or u > width - 0.5 or v > height - 0.5:
        return False, 0, 0, 0, 0, 0.0, 0.0, 0.0, 0.0
    i0, fy = _grid_pos(gy, gy[0], sy, v)
    j0, fx = _grid_pos(gx, gx[0], sx, u)
    i1 = min(i0 + 1, gy.shape[0] - 1)
    j1 = min(j0 + 1, gx.shape[0] - 1)
    w00 = (1 - fy) * (1 - fx)
    w01 = (1 - fy) * fx
    w10 = fy * (1 - fx)
    w11 = fy * fx
    if cell_depth.shape[0] > 0:
        z = band_uv[e, 2]
        tol = depth_tol_m + depth_tol_per_m * z
        w00 *= _consistent(cell_depth[i0, j0], z, tol)
        w01 *= _consistent(cell_depth[i0, j1], z, tol)
        w10 *= _consistent(cell_depth[i1, j0], z, tol)
        w11 *= _consistent(cell_depth[i1, j1], z, tol)
        total = w00 + w01 + w10 + w11
        if total <= 1e-6:
            return False, 0, 0, 0, 0, 0.0, 0.0, 0.0, 0.0
        w00 /= total
        w01 /= total
        w10 /= total
        w11 /= total
    return True, i0, i1, j0, j1, w00, w01, w10, w11


@nb.njit(inline="always", cache=True)
def _consistent(d_cell, z, tol):
    """1.0 when a cell's depth agrees with the voxel's (or is unknown), else 0.0."""
    if d_cell <= 0.0 or abs(d_cell - z) <= tol:
        return 1.0
    return 0.0


@nb.njit(cache=True)
def _uniform_step(g):
    """The grid's spacing when evenly spaced (to 1e-6 relative), else 0."""
    n = g.shape[0]
    if n < 2:
        return 0.0
    step = (g[n - 1] - g[0]) / (n - 1)
    for i in range(1, n):
        if abs(g[i] - g[i - 1] - step) > 1e-6 * abs(step):
            return 0.0
    return step
