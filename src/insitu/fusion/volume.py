"""The sparse multichannel TSDF volume.

Storage is sparse in blocks of ``B^3`` voxels, allocated only where the truncation band of
observed depth reaches, so no bounds are needed in advance and frames can be added at any time.
Every running average is kept as (weighted sum, weight), and the wide pooled channels as
(fp16 mean, weight): two volumes fused from disjoint frame sets merge into the volume fused
from all frames (up to float rounding; pooled means to fp16 precision, see
:mod:`insitu.fusion.channels`).

On CPU the per-frame work runs in numba kernels; on CUDA (or with ``backend="torch"``) in
torch ops that compute the same thing.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from insitu.capture.frame import Frame
from insitu.device import resolve_device
from insitu.errors import ConfigError, InsituError, ShapeError
from insitu.fusion import kernels_numba as kn
from insitu.fusion import kernels_torch as kt
from insitu.fusion.blockindex import (
    HashBlockIndex,
    pack_keys_torch,
    sorted_lookup,
    unpack_keys_torch,
)
from insitu.fusion.channels import Channel, _grow
from insitu.fusion.config import COLOR, ChannelSpec, FusionConfig
from insitu.fusion.weights import cell_depths, view_weights
from insitu.memory import trim_heap
from insitu.models.base import FeatureMap

ARRAYS_FORMAT = "insitu-volume"
ARRAYS_FORMAT_VERSION = 3
"""The newest layout of :meth:`Volume.to_arrays` and the files of :mod:`insitu.fusion.io`:
1, float32 sums; 2 adds the compact layout (``pooled: "mean_fp16"``: pooled channels as
their fp16 means); 3, pooled rows per cell of voxels (``config.channel_cell_m``; listed at
each cell's first voxel), written only when the cells are larger than one voxel, so that
earlier readers refuse what they would misread."""
VIEW_SUMS = ("view_down_sum", "view_origin_sum")
"""Per-frame camera sums a volume keeps beside its voxels (added when volumes merge)."""


class Volume:
    """Sparse TSDF + weight + named channels, on CPU or CUDA.

    Example:
        >>> vol = Volume(FusionConfig(voxel_size_m=0.04))
        >>> for frame in open_capture("scan/"):
        ...     vol.integrate(frame)
        >>> mesh = extract_mesh(vol)  # insitu.scene.mesh
    """

    def __init__(
        self,
        config: FusionConfig | None = None,
        *,
        channels: tuple[ChannelSpec, ...] = (COLOR,),
        device: str | torch.device | None = None,
        backend: str = "auto",
    ) -> None:
        self.config = config or FusionConfig()
        self.device = resolve_device(device)
        if backend == "auto":
            backend = "numba" if self.device.type == "cpu" else "torch"
        if backend not in ("numba", "torch") or (backend == "numba" and self.device.type != "cpu"):
            raise ConfigError(f"backend {backend!r} is not available on device {self.device}")
        self.backend = backend
        names = [c.name for c in channels]
        if len(set(names)) != len(names):
            raise ConfigError(f"duplicate channel names in {names}")
        self.nvox = self.config.block_voxels**3
        self.n_blocks = 0
        self.frames_integrated = 0
        self.view_down_sum = np.zeros(3, dtype=np.float64)
        """Sum over integrated frames of the camera's image-down axis in world coordinates: a
        hand-held or head-worn device is held roughly upright, so its normalised mean is a
        prior for the gravity direction (refined on the surface by :mod:`insitu.scene`)."""
        self.view_origin_sum = np.zeros(3, dtype=np.float64)
        """Sum of the camera centres in world coordinates (their mean: where the device was
        held, e.g. above the floor)."""
        self._cap = 0
        self._keys = torch.zeros(0, dtype=torch.int64, device=self.device)
        self._coords = torch.zeros((0, 3), dtype=torch.int32, device=self.device)
        self._tsdf_sum = torch.zeros((0, self.nvox), dtype=torch.float32, device=self.device)
        self._weight = torch.zeros((0, self.nvox), dtype=torch.float32, device=self.device)
        self._stamp = np.zeros(0, dtype=np.int64)
        self._frame_id = 0
        self.channels: dict[str, Channel] = {
            c.name: Channel(
                c,
                self.nvox,
                self.device,
                block_voxels=self.config.block_voxels,
                cell_voxels=self.config.channel_cell_voxels,
            )
            for c in channels
        }
        self._index: HashBlockIndex | None = None
        self._sorted: tuple[torch.Tensor, torch.Tensor] | None = None
        self._band: tuple[np.ndarray, ...] | None = None
        self._depth_buffer: np.ndarray | None = None
        self._released = False

    # ----------------------------------------------------------------------------- views
    @property
    def block_coords(self) -> torch.Tensor:
        """(N, 3) int32 block coordinates, in allocation order."""
        return self._coords[: self.n_blocks]

    @property
    def tsdf_sum(self) -> torch.Tensor:
        """(N, B^3) weighted sum of truncated signed distances (in units of truncation)."""
        return self._tsdf_sum[: self.n_blocks]

    @property
    def weight(self) -> torch.Tensor:
        """(N, B^3) summed view weights; 0 = never observed."""
        return self._weight[: self.n_blocks]

    def tsdf(self) -> torch.Tensor:
        """(N, B^3) running-average TSDF in [-1, 1]; 1 where unobserved."""
        w = self.weight
        # One output and one temporary (the clamped weights): a ``where`` of a quotient and
        # a tensor of ones held four arrays of the volume's size at once (170 MB at 2 cm on
        # a ScanNet room, the peak of building its scene).
        out = torch.div(self.tsdf_sum, w.clamp(min=1e-12))
        return out.masked_fill_(w <= 0, 1.0)

    def voxel_coords(self) -> torch.Tensor:
        """(N, B^3, 3) int64 voxel coordinates of every allocated voxel."""
        local = kt.local_voxel_offsets(self.config.block_voxels, self.device)
        return self.block_coords.to(torch.int64)[:, None, :] * self.config.block_voxels + local

    def voxel_coords_of(self, flat: torch.Tensor) -> torch.Tensor:
        """(M, 3) int64 voxel coordinates of flat voxel indices (row * B^3 + local)."""
        B = self.config.block_voxels
        flat = flat.to(self.device, torch.int64)
        block = self.block_coords[torch.div(flat, self.nvox, rounding_mode="floor")]
        local = kt.local_voxel_offsets(B, self.device)[flat % self.nvox]
        return block.to(torch.int64) * B + local

    def flat_index(self, voxel_coords: torch.Tensor) -> torch.Tensor:
        """Flat indices (row * B^3 + local) of integer voxel coordinates (M, 3); -1 if absent."""
        B = self.config.block_voxels
        vc = voxel_coords.to(self.device, torch.int64)
        blk = torch.div(vc, B, rounding_mode="floor")
        loc = vc - blk * B
        rows = self.rows_of(blk)
        local = (loc[:, 0] * B + loc[:, 1]) * B + loc[:, 2]
        return torch.where(rows >= 0, rows * self.nvox + local, torch.full_like(rows, -1))

    @property
    def n_voxels(self) -> int:
        return self.n_blocks * self.nvox

    def observed_voxels(self) -> int:
        return int((self.weight > 0).sum())

    def nbytes(self) -> int:
        own = sum(t.numel() * t.element_size() for t in (self.tsdf_sum, self.weight))
        return own + sum(c.nbytes(self.n_blocks) for c in self.channels.values())

    def release_pooled(self, *names: str) -> None:
        """Free pooled channels' rows (features, class probabilities: most of a semantic
        volume's memory) once nothing will read them again, e.g. when the scene has read its
        surface's and the volume is not kept: the channels ``names``, or every pooled one.
        Geometry and colour stay (meshing works); the volume can no longer be integrated
        into, merged or saved."""
        for name, ch in self.channels.items():
            if ch.spec.pooled and (not names or name in names):
                ch.release()
        self._released = True
        trim_heap()  # arrays below malloc's mmap threshold went back to its heap

    def release_geometry(self) -> None:
        """Free the TSDF, the weights, the blocks and the dense channels (colour) once nothing
        will read them again, e.g. when the scene has its mesh, normals and surface colours
        and the volume is not kept. The pooled channels stay readable by the flat voxel
        indices taken before (:meth:`release_pooled` frees them); the volume then has no
        blocks and can no longer be integrated into, merged or saved."""
        dev = self.device
        self._keys = torch.zeros(0, dtype=torch.int64, device=dev)
        self._coords = torch.zeros((0, 3), dtype=torch.int32, device=dev)
        self._tsdf_sum = torch.zeros((0, self.nvox), dtype=torch.float32, device=dev)
        self._weight = torch.zeros((0, self.nvox), dtype=torch.float32, device=dev)
        self._stamp = np.zeros(0, dtype=np.int64)
        for ch in self.channels.values():
            if not ch.spec.pooled:
                ch.sum = torch.zeros((0, ch.spec.width), dtype=torch.float32, device=dev)
                ch.w = torch.zeros(0, dtype=torch.float32, device=dev)
        self.n_blocks = self._cap = 0
        self._index = self._sorted = None
        self.drop_scratch()
        self._released = True
        trim_heap()

    def drop_scratch(self) -> None:
        """Free the per-frame buffers kept from one frame to the next (tens of MB at 2 cm),
        when no frame will follow for a while: the next frame allocates them again."""
        self._band = self._depth_buffer = None

    def _check_whole(self, action: str) -> None:
        if self._released:
            raise InsituError(f"cannot {action}: the volume's pooled channels were released")

    # ----------------------------------------------------------------------------- growth
    def _reserve_blocks(self, needed: int) -> None:
        if needed <= self._cap:
            return
        cap = max(needed, 2 * self._cap, 1024)

        def grow(t: torch.Tensor, fill: float = 0) -> torch.Tensor:
            out = torch.full((cap, *t.shape[1:]), fill, dtype=t.dtype, device=t.device)
            out[: self.n_blocks] = t[: self.n_blocks]
            return out

        self._keys = grow(self._keys, -1)
        self._coords = grow(self._coords)
        # The per-voxel sums start at zero: calloc'd on CPU (channels' _grow), so the spare
        # capacity (up to as much again as the blocks in use) costs no memory until written.
        self._tsdf_sum = _grow(self._tsdf_sum, cap, self.n_blocks)
        self._weight = _grow(self._weight, cap, self.n_blocks)
        stamp = np.full(cap, -1, dtype=np.int64)
        stamp[: self.n_blocks] = self._stamp[: self.n_blocks]
        self._stamp = stamp
        for ch in self.channels.values():
            ch.reserve_blocks(cap, self.n_blocks)
        self._cap = cap

    def _blocks_added(self, n_old: int, n_new: int) -> None:
        """Blocks ``n_old .. n_new - 1`` are in use (their keys and coordinates set)."""
        for ch in self.channels.values():
            ch.blocks_added(n_old, n_new)
        self.n_blocks = n_new

    def _append_keys(self, keys: torch.Tensor) -> torch.Tensor:
        """Allocate blocks for new packed ``keys``; returns their rows."""
        n0, n = self.n_blocks, len(keys)
        self._reserve_blocks(n0 + n)
        self._keys[n0 : n0 + n] = keys
        self._coords[n0 : n0 + n] = unpack_keys_torch(keys)
        self._blocks_added(n0, n0 + n)
        self._index = None
        self._sorted = None
        return torch.arange(n0, n0 + n, device=self.device)

    def rows_of(self, coords: torch.Tensor, *, allocate: bool = False) -> torch.Tensor:
        """Rows of blocks with coordinates ``coords`` (N, 3); -1 where absent (or allocated)."""
        keys = pack_keys_torch(coords.to(self.device))
        if self._sorted is None:
            sk, order = torch.sort(self._keys[: self.n_blocks])
            self._sorted = (sk, order)
        rows = sorted_lookup(*self._sorted, keys)
        if allocate and bool((rows < 0).any()):
            missing = torch.unique(keys[rows < 0])
            self._append_keys(missing)
            return self.rows_of(coords)
        return rows

    # ------------------------------------------------------------------------- integration
    def integrate(self, frame: Frame, maps: dict[str, FeatureMap] | None = None) -> int:
        """Fuse one frame; returns the number of blocks it touched.

        Args:
            frame: posed RGB-D frame (depth in metres, camera-to-world pose).
            maps: per-channel maps for channels other than ``color`` (features, class
                probabilities), in colour-image pixel positions. A channel without a map in
                this call is left unchanged for this frame.
        """
        self._check_whole("integrate")
        maps = maps or {}
        unknown = set(maps) - set(self.channels)
        if unknown:
            raise ConfigError(f"maps for undeclared channels: {sorted(unknown)}")
        for name, fmap in maps.items():
            width = self.channels[name].spec.width
            if fmap.dim != width:
                raise ShapeError(f"map {name!r}: expected {width} channels, got {fmap.dim}")
        depth = self._depth_within_range(frame.depth)
        T_world_cam = frame.T_world_cam.astype(np.float64)
        T_cam_world = np.linalg.inv(T_world_cam)
        view_w = view_weights(
            depth, frame.K_depth, mode=self.config.weight_mode, confidence=frame.confidence
        )
        if self.backend == "numba":
            # Colour is fused inside the TSDF kernel; the band lists only what maps sample.
            band_m = self.config.channel_band_m if maps else 0.0
            rows, band = self._integrate_numba(
                frame, depth, T_world_cam, T_cam_world, view_w, band_m
            )
        else:
            rows, band = self._integrate_torch(frame, depth, T_world_cam, T_cam_world, view_w)
        for name, ch in self.channels.items():
            if name == COLOR.name and self.backend == "numba":
                continue
            if name == COLOR.name:
                h, w = frame.color_hw
                ch.accumulate(
                    band,
                    frame.rgb,
                    np.arange(w, dtype=np.float64),
                    np.arange(h, dtype=np.float64),
                    (h, w),
                    backend=self.backend,
                )
            elif name in maps:
                m = maps[name]
                cell_depth = cell_depths(depth, frame, m.x, m.y)
                # Cells a corner apart see points about spacing * z / f apart laterally; allow
                # the depth to change that much twice over (surfaces up to ~60 degrees).
                spacing_px = (
                    float((m.x[-1] - m.x[0]) / max(1, len(m.x) - 1)) if len(m.x) > 1 else 1.0
                )
                ch.accumulate(
                    band,
                    m.features,
                    m.x,
                    m.y,
                    m.image_hw,
                    backend=self.backend,
                    cell_depth=cell_depth,
                    depth_tol_m=self.config.trunc_m,
                    depth_tol_per_m=2.0 * spacing_px / float(frame.K_color[0, 0]),
                    max_sdf_m=self.config.channel_band_m,
                )
        self.frames_integrated += 1
        self.view_down_sum += T_world_cam[:3, 1]
        self.view_origin_sum += T_world_cam[:3, 3]
        return len(rows)

    def _depth_within_range(self, depth: np.ndarray) -> np.ndarray:
        """``depth`` with readings beyond ``config.depth_max_m`` set to 0 (none), in a buffer
        kept from frame to frame (only for this call: nothing holds it after ``integrate``):
        a fresh copy of each frame's depth cost its page faults, 0.6 ms of a 640 x 480 frame's
        7 ms at 2 cm."""
        limit = self.config.depth_max_m
        if limit is None:
            return depth
        buf = self._depth_buffer
        if buf is None or buf.shape != depth.shape:
            buf = self._depth_buffer = np.empty(depth.shape, dtype=np.float32)
        np.copyto(buf, depth)
        buf[buf > limit] = 0
        return buf

    def _integrate_numba(self, frame, depth, T_world_cam, T_cam_world, view_w, band_m):
        cfg = self.config
        K = frame.K_depth.astype(np.float64)
        stride = cfg.pixel_stride(depth.shape[1])
        if self._index is None:
            self._index = HashBlockIndex(self._keys[: self.n_blocks].numpy())
        touched = np.empty(max(1024, self._cap), dtype=np.int32)
        while True:
            self._frame_id += 1
            status, n_blocks, n_touched = kn.allocate_blocks(
                depth,
                K[0, 0],
                K[1, 1],
                K[0, 2],
                K[1, 2],
                T_world_cam,
                stride,
                cfg.trunc_m,
                cfg.block_m,
                self._index.table_keys,
                self._index.table_vals,
                self._keys.numpy(),
                self.n_blocks,
                self._stamp,
                self._frame_id,
                touched,
            )
            if n_blocks > self.n_blocks:  # record coordinates of the new blocks
                new = self._keys[self.n_blocks : n_blocks]
                self._coords[self.n_blocks : n_blocks] = unpack_keys_torch(new)
                self._blocks_added(self.n_blocks, n_blocks)
                self._sorted = None
            if status == kn.OK:
                break
            if status == kn.NEED_BLOCKS:
                self._reserve_blocks(max(1024, 2 * self._cap))
                touched = np.empty(self._cap, dtype=np.int32)
            else:
                self._index.size = self.n_blocks
                self._index.reserve(self.n_blocks, self._keys.numpy())
        self._index.size = self.n_blocks
        band_flat, band_uv, band_w, band_count, band_sdf = self._band_buffers(n_touched)
        kn.integrate_tsdf(
            touched,
            n_touched,
            self._coords.numpy(),
            cfg.block_voxels,
            cfg.voxel_size_m,
            depth,
            K,
            T_cam_world,
            cfg.trunc_m,
            frame.K_color.astype(np.float64),
            frame.T_color_depth.astype(np.float64),
            view_w,
            self._tsdf_sum.numpy(),
            self._weight.numpy(),
            *self._color_arrays(frame),
            band_m,
            band_flat,
            band_uv,
            band_w,
            band_count,
            band_sdf,
        )
        return touched[:n_touched], (band_flat, band_uv, band_w, band_count, band_sdf)

    def _color_arrays(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the numba TSDF kernel adds colour from and to: the frame's RGB and the colour
        channel's sums and weights (all empty without a colour channel)."""
        ch = self.channels.get(COLOR.name)
        if ch is None:
            return (
                np.zeros((0, 0, 3), np.uint8),
                np.zeros((0, 3), np.float32),
                np.zeros(0, np.float32),
            )
        return np.ascontiguousarray(frame.rgb, np.uint8), ch.sum.numpy(), ch.w.numpy()

    def _band_buffers(self, n_touched: int) -> tuple[np.ndarray, ...]:
        """The numba kernels' per-frame band arrays for ``n_touched`` blocks (``B^3`` entries
        per block, see ``kernels_numba.integrate_tsdf``), kept from frame to frame: fresh
        arrays of this size cost a page fault per 4 KiB on first write, several ms a frame."""
        if self._band is None or len(self._band[3]) < n_touched:
            cap = max(n_touched, 2 * (len(self._band[3]) if self._band is not None else 0), 256)
            m = cap * self.nvox
            self._band = (
                np.empty(m, dtype=np.int64),
                np.empty((m, 3), dtype=np.float32),
                np.empty(m, dtype=np.float32),
                np.empty(cap, dtype=np.int64),
                np.empty(m, dtype=np.float32),
            )
        m = n_touched * self.nvox
        flat, uv, w, count, sdf = self._band
        return flat[:m], uv[:m], w[:m], count[:n_touched], sdf[:m]

    def _integrate_torch(self, frame, depth, T_world_cam, T_cam_world, view_w):
        cfg, dev = self.config, self.device

        def tt(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(a, dtype=np.float32), device=dev)

        depth_t = tt(depth)
        coords = kt.candidate_block_coords(
            depth_t,
            tt(frame.K_depth),
            tt(T_world_cam),
            pixel_stride=cfg.pixel_stride(depth.shape[1]),
            trunc_m=cfg.trunc_m,
            block_m=cfg.block_m,
        )
        rows = self.rows_of(coords, allocate=True)
        band = kt.integrate_tsdf(
            rows,
            self._coords,
            bdim=cfg.block_voxels,
            voxel_m=cfg.voxel_size_m,
            depth=depth_t,
            K_depth=tt(frame.K_depth),
            T_cam_world=tt(T_cam_world),
            trunc_m=cfg.trunc_m,
            K_color=tt(frame.K_color),
            T_color_depth=tt(frame.T_color_depth),
            tsdf_sum=self._tsdf_sum,
            weight=self._weight,
            view_w=tt(view_w) if view_w.size else None,
        )
        return rows, band

    # ------------------------------------------------------------------------------ merge
    def merge_(self, other: Volume) -> Volume:
        """Add ``other``'s sums and weights into this volume (in place); returns self.

        Both volumes must share voxel size, truncation, block size and channels.
        """
        return self.merge_arrays_(*other.to_arrays())

    def merge_arrays_(self, header: dict, arrays: dict[str, np.ndarray]) -> Volume:
        """Add a volume given as :meth:`to_arrays` output (a Ray partial, say) into this one,
        without building it; returns self. The sums add exactly: each voxel of the other
        volume lands on one voxel here."""
        self._check_whole("merge")
        geometry = ("voxel_size_m", "trunc_voxels", "block_voxels")
        mine = tuple(getattr(self.config, k) for k in geometry)
        theirs = tuple(header["config"][k] for k in geometry)
        if mine != theirs:
            raise ConfigError(
                f"cannot merge volumes with (voxel, trunc, block) {mine} and {theirs}"
            )
        specs = [ChannelSpec(**c) for c in header["channels"]]
        if [c.spec for c in self.channels.values()] != specs:
            raise ConfigError("cannot merge volumes with different channels")
        theirs_cell = _saved_config(header).channel_cell_voxels
        if any(c.spec.pooled for c in self.channels.values()) and (
            theirs_cell != self.config.channel_cell_voxels
        ):
            raise ConfigError(
                f"cannot merge volumes whose pooled channels have cells of "
                f"{self.config.channel_cell_voxels} and {theirs_cell} voxels"
            )
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
            coords = torch.as_tensor(arrays["block_coords"], device=self.device)
            rows = self.rows_of(coords, allocate=True)
            self._tsdf_sum.index_add_(
                0, rows, torch.as_tensor(arrays["tsdf_sum"], device=self.device)
            )
            self._weight.index_add_(0, rows, torch.as_tensor(arrays["weight"], device=self.device))
            for name, ch in self.channels.items():
                prefix = f"{name}."
                ch.add_arrays(
                    {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}, rows
                )
        self.frames_integrated += int(header.get("frames_integrated", 0))
        for key in VIEW_SUMS:
            getattr(self, key)[:] += np.asarray(header.get(key, (0.0, 0.0, 0.0)), np.float64)
        return self

    # -------------------------------------------------------------------------- as arrays
    def to_arrays(self, *, compact: bool = False) -> tuple[dict, dict[str, np.ndarray]]:
        """The volume as a JSON-able header and numpy arrays of its running sums
        (``block_coords``, ``tsdf_sum``, ``weight``, and ``NAME.sum`` / ``NAME.weight`` /
        ``NAME.voxels`` per channel, see :meth:`Channel.to_arrays`): what files and Ray's
        object store hold. :meth:`from_arrays` and :meth:`merge_arrays_` read it back.

        ``compact``: pooled channels as their fp16 means (``NAME.mean``, what they store)
        instead of float32 sums, half the bytes (format 2, ``pooled: "mean_fp16"``).
        """
        from insitu import __version__

        self._check_whole("export the volume's arrays")
        arrays = {
            "block_coords": self.block_coords.cpu().numpy(),
            "tsdf_sum": self.tsdf_sum.cpu().numpy(),
            "weight": self.weight.cpu().numpy(),
        }
        for name, ch in self.channels.items():
            parts = ch.to_arrays(self.n_blocks, means=compact)
            arrays |= {f"{name}.{k}": v for k, v in parts.items()}
        cells = any(ch.cell > 1 for ch in self.channels.values())
        header = {
            "format": ARRAYS_FORMAT,
            "format_version": 3 if cells else 2 if compact else 1,
            "software": f"insitu {__version__}",
            "config": self.config.to_dict(),
            "channels": [
                {"name": c.spec.name, "width": c.spec.width, "pooled": c.spec.pooled}
                for c in self.channels.values()
            ],
            "n_blocks": self.n_blocks,
            "frames_integrated": self.frames_integrated,
        } | {key: [float(v) for v in getattr(self, key)] for key in VIEW_SUMS}
        if compact:
            header["pooled"] = "mean_fp16"
        return header, arrays

    @classmethod
    def from_arrays(
        cls,
        header: dict,
        arrays: dict[str, np.ndarray],
        *,
        device: str | torch.device | None = None,
    ) -> Volume:
        """The volume :meth:`to_arrays` gave ``(header, arrays)`` for (arrays may be read-only:
        they are copied). Raises KeyError for a missing array, InsituError for duplicate
        blocks."""
        specs = tuple(ChannelSpec(**c) for c in header["channels"])
        vol = cls(_saved_config(header), channels=specs, device=device)
        with warnings.catch_warnings():
            # Arrays from np.load or Ray's object store are read-only; they are only read
            # here (copied into the volume's own tensors), never written.
            warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
            coords = torch.as_tensor(arrays["block_coords"], dtype=torch.int32, device=vol.device)
            keys = pack_keys_torch(coords)
            if len(torch.unique(keys)) != len(keys):
                raise InsituError("volume has duplicate block coordinates")
            rows = vol._append_keys(keys)
            vol._tsdf_sum[rows] = torch.as_tensor(arrays["tsdf_sum"], device=vol.device)
            vol._weight[rows] = torch.as_tensor(arrays["weight"], device=vol.device)
            for name, ch in vol.channels.items():
                prefix = f"{name}."
                ch.load_arrays(
                    {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)},
                    vol.n_blocks,
                )
        vol.frames_integrated = int(header.get("frames_integrated", 0))
        # Volumes written before the view priors existed have none (zeros: no prior).
        for key in VIEW_SUMS:
            setattr(vol, key, np.asarray(header.get(key, (0.0, 0.0, 0.0)), np.float64))
        return vol

    # ----------------------------------------------------------------------------- device
    def to(self, device: str | torch.device) -> Volume:
        """A copy of this volume on ``device``."""
        return Volume.from_arrays(*self.to_arrays(), device=device)


def _saved_config(header: dict) -> FusionConfig:
    """The fusion config of :meth:`Volume.to_arrays` output; volumes written before pooled
    cells kept a row per voxel."""
    return FusionConfig(**({"channel_cell_m": 0.0} | header["config"]))
