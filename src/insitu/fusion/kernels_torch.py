"""Torch twins of the numba kernels: the CUDA path (and a CPU reference in tests).

Same conventions and the same results as ``kernels_numba`` (to float32 rounding): see there.
"""

from __future__ import annotations

import torch


def candidate_block_coords(
    depth: torch.Tensor,
    K: torch.Tensor,
    T_world_cam: torch.Tensor,
    *,
    pixel_stride: int,
    trunc_m: float,
    block_m: float,
) -> torch.Tensor:
    """(N, 3) unique int32 coordinates of the blocks within the truncation band of ``depth``."""
    d = depth[::pixel_stride, ::pixel_stride]
    vs, us = torch.nonzero(d > 0, as_tuple=True)
    z = d[vs, us]
    u = us.to(z.dtype) * pixel_stride
    v = vs.to(z.dtype) * pixel_stride
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cam = torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], dim=1)
    world = cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    r = (trunc_m * 1.25 + pixel_stride * z / torch.minimum(fx, fy))[:, None]
    lo = torch.floor((world - r) / block_m).to(torch.int64)
    hi = torch.floor((world + r) / block_m).to(torch.int64)
    span = int((hi - lo).max().item()) + 1 if len(z) else 0
    out = []
    for dx in range(span):
        for dy in range(span):
            for dz in range(span):
                off = torch.tensor([dx, dy, dz], device=depth.device)
                c = lo + off
                keep = (c <= hi).all(dim=1)
                out.append(c[keep])
    if not out:
        return torch.zeros((0, 3), dtype=torch.int32, device=depth.device)
    return torch.unique(torch.cat(out), dim=0).to(torch.int32)


def local_voxel_offsets(bdim: int, device: torch.device) -> torch.Tensor:
    """(B^3, 3) int64 voxel offsets inside a block, x-major (matches the numba kernels)."""
    r = torch.arange(bdim, device=device)
    gx, gy, gz = torch.meshgrid(r, r, r, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1), gz.reshape(-1)], dim=1)


def integrate_tsdf(
    rows: torch.Tensor,
    block_coords: torch.Tensor,
    *,
    bdim: int,
    voxel_m: float,
    depth: torch.Tensor,
    K_depth: torch.Tensor,
    T_cam_world: torch.Tensor,
    trunc_m: float,
    K_color: torch.Tensor,
    T_color_depth: torch.Tensor,
    tsdf_sum: torch.Tensor,
    weight: torch.Tensor,
    view_w: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Update the TSDF of every voxel of blocks ``rows`` in place.

    ``view_w``: optional (h, w) per-pixel weights (None: weight 1).

    Returns the band: flat voxel indices (M,), colour-camera pixel positions and depths
    (M, 3: u, v, z), view weights (M,) and signed distances in metres (M,) of the voxels
    within the truncation band.
    """
    h, w = depth.shape
    nvox = bdim**3
    local = local_voxel_offsets(bdim, depth.device)
    vox = block_coords[rows].to(torch.int64)[:, None, :] * bdim + local[None]  # (T, B^3, 3)
    world = vox.to(torch.float32) * voxel_m
    cam = world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = cam[..., 2]
    zs = torch.where(z > 1e-6, z, torch.ones_like(z))
    u = torch.floor(K_depth[0, 0] * cam[..., 0] / zs + K_depth[0, 2] + 0.5).to(torch.int64)
    v = torch.floor(K_depth[1, 1] * cam[..., 1] / zs + K_depth[1, 2] + 0.5).to(torch.int64)
    ok = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d = torch.zeros_like(z)
    d[ok] = depth[v[ok], u[ok]]
    sdf = d - z
    ok &= (d > 0) & (sdf >= -trunc_m)
    tsdf = torch.clamp(sdf / trunc_m, max=1.0)
    wv = ok.to(torch.float32)
    if view_w is not None:
        pix = torch.zeros_like(z)
        pix[ok] = view_w[v[ok], u[ok]]
        wv = wv * pix
        ok &= wv > 0
    tsdf_sum[rows] += torch.where(ok, tsdf, torch.zeros_like(tsdf)) * wv
    weight[rows] += wv
    band = ok & (sdf < trunc_m)
    cam_c = cam @ T_color_depth[:3, :3].T + T_color_depth[:3, 3]
    band &= cam_c[..., 2] > 1e-6
    t_idx, i_idx = torch.nonzero(band, as_tuple=True)
    flat = rows[t_idx].to(torch.int64) * nvox + i_idx
    cc = cam_c[t_idx, i_idx]
    uv = torch.stack(
        [
            K_color[0, 0] * cc[:, 0] / cc[:, 2] + K_color[0, 2],
            K_color[1, 1] * cc[:, 1] / cc[:, 2] + K_color[1, 2],
            cc[:, 2],
        ],
        dim=1,
    )
    return flat, uv, wv[t_idx, i_idx], sdf[t_idx, i_idx]


def _grid_pos(g: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    n = g.numel()
    if n == 1:
        return torch.zeros_like(p, dtype=torch.int64), torch.zeros_like(p)
    i = (torch.searchsorted(g, p.contiguous(), right=True) - 1).clamp(0, n - 2)
    f = ((p - g[i]) / (g[i + 1] - g[i])).clamp(0.0, 1.0)
    return i, f


def bilinear_samples(
    flat: torch.Tensor,
    uv: torch.Tensor,
    wv: torch.Tensor,
    *,
    gx: torch.Tensor,
    gy: torch.Tensor,
    width: int,
    height: int,
    values: torch.Tensor,
    cell_depth: torch.Tensor | None = None,
    depth_tol_m: float = 0.0,
    depth_tol_per_m: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bilinear samples of ``values`` (h, w, C) at the band voxels' projections: the flat
    indices (M',), samples (M', C) and view weights (M',) of the voxels sampled."""
    u, v, z = uv[:, 0], uv[:, 1], uv[:, 2]
    inside = (u >= -0.5) & (v >= -0.5) & (u <= width - 0.5) & (v <= height - 0.5)
    flat, u, v, z, wv = flat[inside], u[inside], v[inside], z[inside], wv[inside]
    i0, fy = _grid_pos(gy, v)
    j0, fx = _grid_pos(gx, u)
    i1 = (i0 + 1).clamp(max=gy.numel() - 1)
    j1 = (j0 + 1).clamp(max=gx.numel() - 1)
    vals = values.to(torch.float32)
    corners = [(i0, j0), (i0, j1), (i1, j0), (i1, j1)]
    w = torch.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], dim=1)
    if cell_depth is not None:
        tol = depth_tol_m + depth_tol_per_m * z
        ok = torch.stack(
            [(cell_depth[a, b] <= 0) | ((cell_depth[a, b] - z).abs() <= tol) for a, b in corners], 1
        )
        w = w * ok
        total = w.sum(1)
        keep = total > 1e-6
        w = w[keep] / total[keep, None]
        flat, wv = flat[keep], wv[keep]
        corners = [(a[keep], b[keep]) for a, b in corners]
    s = sum(w[:, k : k + 1] * vals[a, b] for k, (a, b) in enumerate(corners))
    return flat, s, wv


def accumulate_channel(
    flat: torch.Tensor, samples: torch.Tensor, wv: torch.Tensor, *, ch_sum, ch_w
) -> None:
    """Add :func:`bilinear_samples` into a dense channel's sums (row = flat voxel), in place."""
    ch_sum.index_add_(0, flat, samples * wv[:, None])
    ch_w.index_add_(0, flat, wv)


def accumulate_channel_means(
    flat: torch.Tensor,
    samples: torch.Tensor,
    wv: torch.Tensor,
    *,
    slots: torch.Tensor,
    ch_mean: torch.Tensor,
    ch_w: torch.Tensor,
) -> None:
    """Fold :func:`bilinear_samples` into a pooled channel's fp16 running means, in place
    (as ``kernels_numba.accumulate_channel_means``). Voxels of one cell share a row: their
    samples are summed per row first, then folded in as one weighted mean."""
    rows = slots[flat].to(torch.int64)
    rows, inverse = torch.unique(rows, return_inverse=True)
    w_add = torch.zeros(len(rows), dtype=torch.float32, device=rows.device).index_add_(
        0, inverse, wv.to(torch.float32)
    )
    s_add = torch.zeros(
        (len(rows), samples.shape[1]), dtype=torch.float32, device=rows.device
    ).index_add_(0, inverse, samples.to(torch.float32) * wv[:, None])
    total = ch_w[rows] + w_add
    ch_w[rows] = total
    m = ch_mean[rows].to(torch.float32)
    mean_add = s_add / w_add.clamp(min=1e-12)[:, None]
    ch_mean[rows] = (m + (w_add / total.clamp(min=1e-12))[:, None] * (mean_add - m)).to(
        ch_mean.dtype
    )
