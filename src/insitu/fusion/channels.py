"""Storage and update of one named channel of a volume.

A dense channel keeps a row for every voxel of every block (cheap for 3-wide colour): exact
float32 weighted sums. A pooled channel keeps rows only for voxels that received a sample,
through a per-voxel slot table, so 512-wide features cost memory per surface voxel, not per
allocated voxel; and its rows are fp16 running means beside float32 weights, half the bytes of
float32 sums (the largest arrays of a semantic volume). Each update is computed in float32 and
rounded once to fp16: a mean is within about ``POOLED_RTOL`` (relative) of the exact float32
average after hundreds of frames, and two volumes merge into the volume of all their frames to
that precision (exactly, before: float32 sums add).
"""

from __future__ import annotations

import mmap

import numpy as np
import torch

from insitu.fusion import kernels_numba as kn
from insitu.fusion import kernels_torch as kt
from insitu.fusion.config import ChannelSpec
from insitu.memory import anonymous_map, lazy_zeros

POOLED_RTOL = 2e-3
"""How close a pooled channel's fp16 running means stay to exact float32 averages (relative
to the values' scale): what tests of merged or re-fused volumes allow. fp16 alone rounds to
2^-11 = 4.9e-4; the per-frame roundings add up to a few times that."""


class Channel:
    def __init__(
        self,
        spec: ChannelSpec,
        nvox: int,
        device: torch.device,
        *,
        block_voxels: int | None = None,
        cell_voxels: int = 1,
    ) -> None:
        self.spec = spec
        self.nvox = nvox
        self.device = device
        self.block = block_voxels or round(nvox ** (1 / 3))
        # Pooled only: voxels per edge of the cell that shares one row (FusionConfig.
        # channel_cell_m); every voxel of a cell maps to its row, so readers need not know.
        self.cell = cell_voxels if spec.pooled else 1
        if self.block % self.cell:
            raise ValueError(f"cell of {self.cell} voxels does not divide blocks of {self.block}")
        # Dense: float32 weighted sums, a row per voxel (N * B^3, C). Pooled: fp16 running
        # means, a row per sampled voxel (rows, C). Both: float32 summed weights per row.
        self.sum = torch.zeros((0, spec.width), dtype=torch.float32, device=device)
        self.means = torch.zeros((0, spec.width), dtype=torch.float16, device=device)
        self.w = torch.zeros(0, dtype=torch.float32, device=device)
        # Pooled rows on CPU live in anonymous memory maps that grow in place (see _reserve_rows).
        self._maps: tuple[mmap.mmap, mmap.mmap] | None = None
        # Pooled only: flat voxel -> row (-1 = none), and the rows in use.
        self.slots = torch.zeros(0, dtype=torch.int32, device=device)
        self.n_rows = 0

    # ------------------------------------------------------------------------- storage
    def reserve_blocks(self, block_cap: int, n_blocks: int) -> None:
        n_old, n_new = n_blocks * self.nvox, block_cap * self.nvox
        if self.spec.pooled:
            # Untouched zero pages: the spare blocks' slots cost no memory until the blocks
            # come into use and :meth:`blocks_added` marks their voxels unsampled.
            # Filled with -1 here, a doubling to 8192 blocks made 34 MB of slots of blocks
            # not yet seen resident (RedKitchen at 2 cm, two pooled channels).
            self.slots = _grow(self.slots, n_new, n_old)
        else:
            self.sum = _grow(self.sum, n_new, n_old)
            self.w = _grow(self.w, n_new, n_old)

    def _reserve_rows(self, rows: int) -> None:
        if rows <= self.means.shape[0]:
            return
        cap = max(rows, 2 * self.means.shape[0], 4096)
        if self.device.type != "cpu":
            self.means = _grow(self.means, cap, self.n_rows)
            self.w = _grow(self.w, cap, self.n_rows)
            return
        # On CPU the rows are anonymous memory maps: the kernel hands out zero pages only
        # when they are first written (spare capacity costs no RSS), and growing remaps the
        # pages in place (mremap) instead of copying them, so the largest array of a semantic
        # volume never exists twice. Where the maps cannot grow in place (the platform has
        # no mremap, or someone still holds a view of the rows), new maps are filled by copy.
        width = self.spec.width
        old = self._maps
        if old is not None:
            self.means = self.w = None  # release our views, or the maps refuse to resize
            try:
                for m, per_row in zip(old, (2 * width, 4), strict=True):
                    m.resize(cap * per_row)
                self.means, self.w = _map_rows(old, width)
                return
            except (BufferError, OSError, SystemError, ValueError):
                self.means, self.w = _map_rows(old, width)
        maps = (anonymous_map(cap * 2 * width), anonymous_map(cap * 4))
        new_means, new_w = _map_rows(maps, width)
        new_means[: self.n_rows] = self.means[: self.n_rows]
        new_w[: self.n_rows] = self.w[: self.n_rows]
        self._maps, self.means, self.w = maps, new_means, new_w

    def blocks_added(self, n_old: int, n_new: int) -> None:
        """Blocks ``n_old .. n_new - 1`` came into use: a pooled channel's slots of their
        voxels say unsampled (-1). Every path that adds blocks calls it."""
        if self.spec.pooled and n_new > n_old:
            self.slots[n_old * self.nvox : n_new * self.nvox] = -1

    def release(self) -> None:
        """Drop a pooled channel's rows and slots (see :meth:`Volume.release_pooled`)."""
        self.means = torch.zeros((0, self.spec.width), dtype=torch.float16, device=self.device)
        self.w = torch.zeros(0, dtype=torch.float32, device=self.device)
        self.slots = torch.zeros(0, dtype=torch.int32, device=self.device)
        self._maps = None  # unmapped once the last view of them is gone
        self.n_rows = 0

    def nbytes(self, n_blocks: int) -> int:
        if not self.spec.pooled:
            return n_blocks * self.nvox * (self.spec.width + 1) * 4
        slots = n_blocks * self.nvox * 4 if self.slots.numel() else 0
        return self.n_rows * (2 * self.spec.width + 4) + slots

    # ---------------------------------------------------------------------- as arrays
    def to_arrays(self, n_blocks: int, *, means: bool = False) -> dict[str, np.ndarray]:
        """The channel as numpy arrays: ``weight`` (rows,) and the float32 weighted sums
        ``sum`` (rows, C), per voxel of the ``n_blocks`` blocks (dense), or per sampled voxel
        with their flat voxel indices in ``voxels`` (pooled, in voxel order). ``means``: a
        pooled channel gives its fp16 running means as they are (``mean``) instead of sums,
        without a float32 copy."""
        if not self.spec.pooled:
            n = n_blocks * self.nvox
            return {"sum": self.sum[:n].cpu().numpy(), "weight": self.w[:n].cpu().numpy()}
        slots = self.slots[: n_blocks * self.nvox].cpu().numpy()
        voxels = np.flatnonzero(slots >= 0)
        if self.cell > 1:  # a row per cell, listed at the cell's first voxel
            voxels = voxels[self._is_cell_origin(voxels)]
        rows = slots[voxels]
        w = self.w[: self.n_rows].cpu().numpy()[rows]
        mean = self.means[: self.n_rows].cpu().numpy()[rows]
        out = {"voxels": voxels.astype(np.int64), "weight": w}
        if means:
            return out | {"mean": mean}
        return out | {"sum": np.multiply(mean, w[:, None], dtype=np.float32)}

    def load_arrays(self, arrays: dict[str, np.ndarray], n_blocks: int) -> None:
        """Set a channel with room for ``n_blocks`` blocks and nothing sampled yet from
        :meth:`to_arrays` output (a pooled channel's as sums or as means)."""
        w = torch.as_tensor(arrays["weight"], device=self.device)
        if not self.spec.pooled:
            n = n_blocks * self.nvox
            self.sum[:n] = torch.as_tensor(arrays["sum"], device=self.device)
            self.w[:n] = w
            return
        voxels = torch.as_tensor(arrays["voxels"], device=self.device).to(torch.int64)
        n = len(voxels)
        self._reserve_rows(n)
        self._set_cells(voxels, torch.arange(n, dtype=torch.int32, device=self.device))
        self.w[:n] = w
        if "mean" in arrays:
            self.means[:n] = torch.as_tensor(arrays["mean"], device=self.device)
        else:
            s = torch.as_tensor(arrays["sum"], device=self.device)
            for sl in _slices(n, self.spec.width):
                self.means[sl] = _divide(s[sl].float(), w[sl]).to(self.means.dtype)
        self.n_rows = n

    # -------------------------------------------------------------------------- access
    def rows_for(self, flat: torch.Tensor) -> torch.Tensor:
        """Storage rows of flat voxel indices (-1 where a pooled channel has none)."""
        if not self.spec.pooled:
            return flat.to(torch.int64)
        return self.slots[flat.to(torch.int64)].to(torch.int64)

    def mean(
        self, flat: torch.Tensor, *, dtype: torch.dtype = torch.float32
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Running means (M, C) as ``dtype`` and weights (M,) at flat voxel indices (0 where
        unsampled).

        Computed a slice of rows at a time into the one output, so a wide channel's means
        cost their own size and no temporaries of it (a pooled channel's fp16 means asked for
        as fp16 are copied as they are).
        """
        rows = self.rows_for(flat)
        out = torch.zeros((len(flat), self.spec.width), dtype=dtype, device=self.device)
        if self.w.numel() == 0:  # nothing sampled yet
            return out, torch.zeros(len(flat), device=self.device)
        ok = rows >= 0
        r = rows.clamp(min=0)
        w = torch.where(ok, self.w[r], torch.zeros_like(self.w[r]))
        for sl in _slices(len(flat), self.spec.width):
            if self.spec.pooled:
                part = self.means[r[sl]]
            else:
                part = _divide(self.sum[r[sl]], w[sl])
            part[w[sl] <= 0] = 0
            out[sl] = part
        return out, w

    # ------------------------------------------------------------------------- updates
    def accumulate(
        self,
        band,
        values,
        x,
        y,
        image_hw: tuple[int, int],
        *,
        backend: str,
        cell_depth: np.ndarray | None = None,
        depth_tol_m: float = 0.0,
        depth_tol_per_m: float = 0.0,
        max_sdf_m: float = np.inf,
    ) -> None:
        """Add bilinear samples of one frame's map at the frame's band voxels.

        Args:
            band: what the backend's TSDF kernel returned: numba (flat, uv, w, count per
                touched block, sdf), torch (flat, uv, w, sdf).
            values: (h, w, C) map, numpy or torch, any numeric dtype.
            x, y: (w,) and (h,) cell centres in colour-image pixels.
            image_hw: (H, W) of the colour image.
            cell_depth: (h, w) depth seen at each cell, for depth-consistent sampling (None:
                no check); see ``kernels_numba.accumulate_channel``.
            max_sdf_m: only band voxels nearer than this to the frame's surface are sampled.
        """
        if cell_depth is None:
            cell_depth = np.zeros((0, 0), dtype=np.float32)
        H, W = image_hw
        if backend == "numba":
            flat, uv, wv, count, sdf = band
            values = _np(values)
            if values.dtype != np.uint8:
                values = values.astype(np.float32, copy=False)
            gx = _np(x).astype(np.float64)
            gy = _np(y).astype(np.float64)
            sampling = (
                flat, uv, wv, count, sdf, max_sdf_m, self.nvox, gx, gy, W, H, values,
                cell_depth, depth_tol_m, depth_tol_per_m,
            )  # fmt: skip
            if not self.spec.pooled:
                kn.accumulate_channel(*sampling, self.sum.numpy(), self.w.numpy())
                return
            # Room for every new band voxel first: a kernel that ran out of rows half-way
            # would leave slots pointing at rows a retry hands out again (two voxels
            # sharing one row).
            slots = self.slots.numpy()
            new = kn.count_new_slots(flat, count, sdf, max_sdf_m, self.nvox, slots)
            self._reserve_rows(self.n_rows + new)
            n = kn.assign_slots(
                flat, count, sdf, max_sdf_m, self.nvox, slots, self.n_rows,
                self.means.shape[0], self.block, self.cell,
            )  # fmt: skip
            assert n >= 0, "pooled channel rows were reserved for the whole band"
            self.n_rows = n
            kn.accumulate_channel_means(
                *sampling, slots, self.means.numpy().view(np.uint16), self.w.numpy()
            )
            return
        flat, uv, wv, sdf = band
        if max_sdf_m < np.inf:
            near = sdf.abs() < max_sdf_m
            flat, uv, wv = flat[near], uv[near], wv[near]
        if self.spec.pooled:
            self._assign_torch(flat)
        flat, samples, wv = kt.bilinear_samples(
            flat,
            uv,
            wv,
            gx=_t(x, self.device).float(),
            gy=_t(y, self.device).float(),
            width=W,
            height=H,
            values=_t(values, self.device),
            cell_depth=_t(cell_depth, self.device) if cell_depth.size else None,
            depth_tol_m=depth_tol_m,
            depth_tol_per_m=depth_tol_per_m,
        )
        if self.spec.pooled:
            kt.accumulate_channel_means(
                flat, samples, wv, slots=self.slots, ch_mean=self.means, ch_w=self.w
            )
        else:
            kt.accumulate_channel(flat, samples, wv, ch_sum=self.sum, ch_w=self.w)

    def _assign_torch(self, flat: torch.Tensor) -> None:
        new = flat[self.slots[flat] < 0]
        if len(new):
            new = torch.unique(self._cell_origin(new.to(torch.int64)))
            self._reserve_rows(self.n_rows + len(new))
            self._set_cells(
                new,
                torch.arange(
                    self.n_rows, self.n_rows + len(new), dtype=torch.int32, device=self.device
                ),
            )
            self.n_rows += len(new)

    # --------------------------------------------------------------------------- cells
    def _cell_origin(self, flat):
        """The first voxel of each flat voxel's cell (numpy or torch int64 arrays)."""
        if self.cell == 1:
            return flat
        B, m = self.block, ~(self.cell - 1)
        local = flat % self.nvox
        x, y, z = (local // (B * B)) & m, ((local // B) % B) & m, (local % B) & m
        return flat - local + (x * B + y) * B + z

    def _is_cell_origin(self, flat: np.ndarray) -> np.ndarray:
        return self._cell_origin(flat) == flat

    def _set_cells(self, origins: torch.Tensor, rows: torch.Tensor) -> None:
        """Point every voxel of the cells starting at ``origins`` at ``rows``."""
        if self.cell == 1:
            self.slots[origins] = rows
            return
        B, c = self.block, self.cell
        d = torch.arange(c, device=self.device)
        offsets = ((d[:, None, None] * B + d[None, :, None]) * B + d[None, None, :]).reshape(-1)
        self.slots[(origins[:, None] + offsets).reshape(-1)] = rows.repeat_interleave(c**3)

    def add_arrays(self, arrays: dict[str, np.ndarray], rows: torch.Tensor) -> None:
        """Add another volume's channel (its :meth:`to_arrays`, sums or means); ``rows[i]``
        is this volume's block for the other volume's block i."""
        nv = self.nvox
        w = torch.as_tensor(arrays["weight"], device=self.device)
        rows = rows.to(torch.int64)
        if not self.spec.pooled:
            local = torch.arange(nv, device=self.device)
            target = (rows[:, None] * nv + local).reshape(-1)
            self.sum.index_add_(0, target, torch.as_tensor(arrays["sum"], device=self.device))
            self.w.index_add_(0, target, w.to(self.w.dtype))
            return
        voxels = torch.as_tensor(arrays["voxels"], device=self.device).to(torch.int64)
        flat = rows[voxels // nv] * nv + voxels % nv  # cells' first voxels: one row each
        self._assign_torch(flat)
        target = self.slots[flat].to(torch.int64)  # one row per voxel (cell): no two alike
        theirs = torch.as_tensor(arrays["mean" if "mean" in arrays else "sum"], device=self.device)
        for sl in _slices(len(target), self.spec.width):
            t, w_other = target[sl], w[sl].to(torch.float32)
            w_mine = self.w[t]
            s_other = theirs[sl].float()
            if "mean" in arrays:
                s_other = s_other * w_other[:, None]
            total = w_mine + w_other
            s = self.means[t].float() * w_mine[:, None] + s_other
            self.means[t] = _divide(s, total).to(self.means.dtype)
            self.w[t] = total


_MEAN_SLICE_BYTES = 16 << 20


def _slices(n: int, width: int) -> list[slice]:
    """Row slices of about ``_MEAN_SLICE_BYTES`` of float32 each (bounded temporaries)."""
    step = max(1, _MEAN_SLICE_BYTES // (4 * width))
    return [slice(i, min(n, i + step)) for i in range(0, n, step)]


def _divide(s: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``s / w`` per row (float32), 0 where the weight is 0."""
    out = s / w.clamp(min=1e-12)[:, None]
    out[w <= 0] = 0
    return out


def _map_rows(maps: tuple[mmap.mmap, mmap.mmap], width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """fp16 (rows, width) means and float32 (rows,) weights over the two maps' memory."""
    s = np.frombuffer(maps[0], dtype=np.float16).reshape(-1, width)
    return torch.from_numpy(s), torch.from_numpy(np.frombuffer(maps[1], dtype=np.float32))


def _np(a) -> np.ndarray:
    return a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)


def _t(a, device: torch.device) -> torch.Tensor:
    if isinstance(a, torch.Tensor):
        return a.to(device)
    return torch.as_tensor(np.array(a), device=device)  # copy: inputs may be read-only


def _grow(t: torch.Tensor, cap: int, keep: int) -> torch.Tensor:
    """``t`` with room for ``cap`` rows, the first ``keep`` copied, the rest zero."""
    if t.device.type == "cpu":
        # Zero pages the kernel hands out when first written: spare capacity is free and
        # only rows in use count towards RSS.
        out = torch.from_numpy(lazy_zeros((cap, *t.shape[1:]), _NP_DTYPE[t.dtype]))
    else:
        out = torch.zeros((cap, *t.shape[1:]), dtype=t.dtype, device=t.device)
    out[:keep] = t[:keep]
    return out


_NP_DTYPE = {torch.float32: np.float32, torch.float16: np.float16, torch.int32: np.int32}
