"""Storage and update of one named channel of a volume.

A dense channel keeps a row for every voxel of every block (cheap for 3-wide colour). A pooled
channel keeps rows only for voxels that received a sample, through a per-voxel slot table:
512-wide features then cost memory per surface voxel, not per allocated voxel.
"""

from __future__ import annotations

import mmap

import numpy as np
import torch

from insitu.fusion import kernels_numba as kn
from insitu.fusion import kernels_torch as kt
from insitu.fusion.config import ChannelSpec


class Channel:
    def __init__(self, spec: ChannelSpec, nvox: int, device: torch.device) -> None:
        self.spec = spec
        self.nvox = nvox
        self.device = device
        self.sum = torch.zeros((0, spec.width), dtype=torch.float32, device=device)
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
            slots = torch.full((n_new,), -1, dtype=torch.int32, device=self.device)
            slots[:n_old] = self.slots[:n_old]
            self.slots = slots
        else:
            self.sum = _grow(self.sum, n_new, n_old)
            self.w = _grow(self.w, n_new, n_old)

    def _reserve_rows(self, rows: int) -> None:
        if rows <= self.sum.shape[0]:
            return
        cap = max(rows, 2 * self.sum.shape[0], 4096)
        if self.device.type != "cpu":
            self.sum = _grow(self.sum, cap, self.n_rows)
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
            self.sum = self.w = None  # release our views, or the maps refuse to resize
            try:
                for m, per_row in zip(old, (4 * width, 4), strict=True):
                    m.resize(cap * per_row)
                self.sum, self.w = _map_rows(old, width)
                return
            except (BufferError, OSError, SystemError, ValueError):
                self.sum, self.w = _map_rows(old, width)
        maps = (_anonymous_map(cap * 4 * width), _anonymous_map(cap * 4))
        new_sum, new_w = _map_rows(maps, width)
        new_sum[: self.n_rows] = self.sum[: self.n_rows]
        new_w[: self.n_rows] = self.w[: self.n_rows]
        self._maps, self.sum, self.w = maps, new_sum, new_w

    def nbytes(self, n_blocks: int) -> int:
        rows = self.n_rows if self.spec.pooled else n_blocks * self.nvox
        per_row = (self.spec.width + 1) * 4
        return rows * per_row + (n_blocks * self.nvox * 4 if self.spec.pooled else 0)

    # ---------------------------------------------------------------------- as arrays
    def to_arrays(self, n_blocks: int) -> dict[str, np.ndarray]:
        """The running sums as numpy arrays: ``sum`` (rows, C) and ``weight`` (rows,), per
        voxel of the ``n_blocks`` blocks (dense), or per sampled voxel with their flat voxel
        indices in ``voxels`` (pooled, in voxel order)."""
        if not self.spec.pooled:
            n = n_blocks * self.nvox
            return {"sum": self.sum[:n].cpu().numpy(), "weight": self.w[:n].cpu().numpy()}
        slots = self.slots[: n_blocks * self.nvox].cpu().numpy()
        voxels = np.flatnonzero(slots >= 0)
        rows = slots[voxels]
        return {
            "voxels": voxels.astype(np.int64),
            "sum": self.sum[: self.n_rows].cpu().numpy()[rows],
            "weight": self.w[: self.n_rows].cpu().numpy()[rows],
        }

    def load_arrays(self, arrays: dict[str, np.ndarray], n_blocks: int) -> None:
        """Set the sums of a channel with room for ``n_blocks`` blocks and nothing sampled
        yet from :meth:`to_arrays` output."""
        s = torch.as_tensor(arrays["sum"], device=self.device)
        w = torch.as_tensor(arrays["weight"], device=self.device)
        if not self.spec.pooled:
            n = n_blocks * self.nvox
            self.sum[:n] = s
            self.w[:n] = w
            return
        voxels = torch.as_tensor(arrays["voxels"], device=self.device)
        self._reserve_rows(len(voxels))
        self.slots[voxels] = torch.arange(len(voxels), dtype=torch.int32, device=self.device)
        self.sum[: len(voxels)] = s
        self.w[: len(voxels)] = w
        self.n_rows = len(voxels)

    # -------------------------------------------------------------------------- access
    def rows_for(self, flat: torch.Tensor) -> torch.Tensor:
        """Storage rows of flat voxel indices (-1 where a pooled channel has none)."""
        if not self.spec.pooled:
            return flat.to(torch.int64)
        return self.slots[flat.to(torch.int64)].to(torch.int64)

    def mean(self, flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Running means (M, C) and weights (M,) at flat voxel indices (0 where unsampled).

        Computed a slice of rows at a time into the one output, so a wide channel's means
        cost their own size and no temporaries of it.
        """
        rows = self.rows_for(flat)
        out = torch.zeros((len(flat), self.spec.width), device=self.device)
        if self.w.numel() == 0:  # nothing sampled yet
            return out, torch.zeros(len(flat), device=self.device)
        ok = rows >= 0
        r = rows.clamp(min=0)
        w = torch.where(ok, self.w[r], torch.zeros_like(self.w[r]))
        step = max(1, _MEAN_SLICE_BYTES // (4 * self.spec.width))
        for i in range(0, len(flat), step):
            sl = slice(i, i + step)
            torch.index_select(self.sum, 0, r[sl], out=out[sl])
            out[sl] /= w[sl].clamp(min=1e-12)[:, None]
            out[sl][w[sl] <= 0] = 0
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
            slots = np.zeros(0, np.int32)
            if self.spec.pooled:
                # Room for every new band voxel first: a kernel that ran out of rows half-way
                # would leave slots pointing at rows a retry hands out again (two voxels
                # sharing one row).
                slots = self.slots.numpy()
                new = kn.count_new_slots(flat, count, sdf, max_sdf_m, self.nvox, slots)
                self._reserve_rows(self.n_rows + new)
                n = kn.assign_slots(
                    flat, count, sdf, max_sdf_m, self.nvox, slots, self.n_rows, self.sum.shape[0]
                )
                assert n >= 0, "pooled channel rows were reserved for the whole band"
                self.n_rows = n
            kn.accumulate_channel(
                flat,
                uv,
                wv,
                count,
                sdf,
                max_sdf_m,
                self.nvox,
                gx,
                gy,
                W,
                H,
                values,
                cell_depth,
                depth_tol_m,
                depth_tol_per_m,
                slots,
                self.sum.numpy(),
                self.w.numpy(),
            )
            return
        flat, uv, wv, sdf = band
        if max_sdf_m < np.inf:
            near = sdf.abs() < max_sdf_m
            flat, uv, wv = flat[near], uv[near], wv[near]
        if self.spec.pooled:
            self._assign_torch(flat)
        kt.accumulate_channel(
            flat,
            uv,
            wv,
            gx=_t(x, self.device).float(),
            gy=_t(y, self.device).float(),
            width=W,
            height=H,
            values=_t(values, self.device),
            slots=self.slots if self.spec.pooled else None,
            cell_depth=_t(cell_depth, self.device) if cell_depth.size else None,
            depth_tol_m=depth_tol_m,
            depth_tol_per_m=depth_tol_per_m,
            ch_sum=self.sum,
            ch_w=self.w,
        )

    def _assign_torch(self, flat: torch.Tensor) -> None:
        new = flat[self.slots[flat] < 0]
        if len(new):
            new = torch.unique(new)
            self._reserve_rows(self.n_rows + len(new))
            self.slots[new] = torch.arange(
                self.n_rows, self.n_rows + len(new), dtype=torch.int32, device=self.device
            )
            self.n_rows += len(new)

    def add_arrays(self, arrays: dict[str, np.ndarray], rows: torch.Tensor) -> None:
        """Add another volume's channel sums (its :meth:`to_arrays`); ``rows[i]`` is this
        volume's block for the other volume's block i."""
        nv = self.nvox
        s = torch.as_tensor(arrays["sum"], device=self.device)
        w = torch.as_tensor(arrays["weight"], device=self.device)
        rows = rows.to(torch.int64)
        if not self.spec.pooled:
            local = torch.arange(nv, device=self.device)
            target = (rows[:, None] * nv + local).reshape(-1)
        else:
            voxels = torch.as_tensor(arrays["voxels"], device=self.device).to(torch.int64)
            flat = rows[voxels // nv] * nv + voxels % nv
            self._assign_torch(flat)
            target = self.slots[flat].to(torch.int64)
        self.sum.index_add_(0, target, s.to(self.sum.dtype))
        self.w.index_add_(0, target, w.to(self.w.dtype))


_MEAN_SLICE_BYTES = 16 << 20


def _anonymous_map(nbytes: int) -> mmap.mmap:
    # Private: a shared anonymous map is a fixed-size shmem object, and its pages past the
    # original size fault (SIGBUS) after mremap grows it.
    return mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)


def _map_rows(maps: tuple[mmap.mmap, mmap.mmap], width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """float32 (rows, width) sums and (rows,) weights over the two maps' memory."""
    s = np.frombuffer(maps[0], dtype=np.float32).reshape(-1, width)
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
        # numpy's zeros come from calloc: pages the volume never writes cost no memory, so
        # spare capacity is free and only rows in use count towards RSS.
        out = torch.from_numpy(np.zeros((cap, *t.shape[1:]), dtype=_NP_DTYPE[t.dtype]))
    else:
        out = torch.zeros((cap, *t.shape[1:]), dtype=t.dtype, device=t.device)
    out[:keep] = t[:keep]
    return out


_NP_DTYPE = {torch.float32: np.float32, torch.int32: np.int32}
