"""Saving and loading volumes without pickle: one ``.npz`` of arrays plus a JSON header.

Two layouts, both read by :func:`load_volume`:

- exact (format 1): every running sum as fused, fp32 (``insitu fuse``, Ray partials);
- compact (format 2, the versions that keep their volume): the pooled channels (features,
  class probabilities) stored as fp16 means beside their fp32 weights, the precision the
  scene keeps for search anyway; geometry, colour and weights exact and deflate-compressed.
"""

from __future__ import annotations

import json
import os
import warnings
import zipfile
from pathlib import Path

import numpy as np
import torch

from insitu import __version__
from insitu.errors import InsituError
from insitu.fusion.blockindex import pack_keys_torch
from insitu.fusion.config import ChannelSpec, FusionConfig

FORMAT = "insitu-volume"
FORMAT_VERSION = 2
"""1: exact sums; 2: adds the compact layout (``pooled: "mean_fp16"``)."""
VIEW_SUMS = ("view_down_sum", "view_origin_sum")
"""Per-frame camera sums a volume keeps beside its voxels (added when volumes merge)."""


def volume_to_arrays(vol) -> tuple[dict, dict[str, np.ndarray]]:
    n = vol.n_blocks
    arrays = {
        "block_coords": vol.block_coords.cpu().numpy(),
        "tsdf_sum": vol.tsdf_sum.cpu().numpy(),
        "weight": vol.weight.cpu().numpy(),
    }
    for name, ch in vol.channels.items():
        if ch.spec.pooled:
            slots = ch.slots[: n * vol.nvox].cpu().numpy()
            voxels = np.flatnonzero(slots >= 0)
            rows = slots[voxels]
            arrays[f"{name}.voxels"] = voxels.astype(np.int64)
            arrays[f"{name}.sum"] = ch.sum[: ch.n_rows].cpu().numpy()[rows]
            arrays[f"{name}.weight"] = ch.w[: ch.n_rows].cpu().numpy()[rows]
        else:
            arrays[f"{name}.sum"] = ch.sum[: n * vol.nvox].cpu().numpy()
            arrays[f"{name}.weight"] = ch.w[: n * vol.nvox].cpu().numpy()
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "software": f"insitu {__version__}",
        "config": vol.config.to_dict(),
        "channels": [
            {"name": c.spec.name, "width": c.spec.width, "pooled": c.spec.pooled}
            for c in vol.channels.values()
        ],
        "n_blocks": n,
        "frames_integrated": vol.frames_integrated,
        "view_down_sum": [float(v) for v in vol.view_down_sum],
        "view_origin_sum": [float(v) for v in vol.view_origin_sum],
    }
    return header, arrays


def volume_from_arrays(header: dict, arrays: dict[str, np.ndarray], *, device=None):
    with warnings.catch_warnings():
        # Arrays from np.load(mmap) or Ray's object store are read-only; they are only read
        # here (copied into the volume's own tensors), never written.
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        return _volume_from_arrays(header, arrays, device=device)


def _volume_from_arrays(header: dict, arrays: dict[str, np.ndarray], *, device=None):
    from insitu.fusion.volume import Volume

    specs = tuple(ChannelSpec(**c) for c in header["channels"])
    vol = Volume(FusionConfig(**header["config"]), channels=specs, device=device)
    coords = torch.as_tensor(arrays["block_coords"], dtype=torch.int32, device=vol.device)
    keys = pack_keys_torch(coords)
    if len(torch.unique(keys)) != len(keys):
        raise InsituError("volume file has duplicate block coordinates")
    rows = vol._append_keys(keys)
    vol._tsdf_sum[rows] = torch.as_tensor(arrays["tsdf_sum"], device=vol.device)
    vol._weight[rows] = torch.as_tensor(arrays["weight"], device=vol.device)
    n = len(coords) * vol.nvox
    for name, ch in vol.channels.items():
        s = torch.as_tensor(arrays[f"{name}.sum"], device=vol.device)
        w = torch.as_tensor(arrays[f"{name}.weight"], device=vol.device)
        if ch.spec.pooled:
            voxels = torch.as_tensor(arrays[f"{name}.voxels"], device=vol.device)
            ch._reserve_rows(len(voxels))
            ch.slots[voxels] = torch.arange(len(voxels), dtype=torch.int32, device=vol.device)
            ch.sum[: len(voxels)] = s
            ch.w[: len(voxels)] = w
            ch.n_rows = len(voxels)
        else:
            ch.sum[:n] = s
            ch.w[:n] = w
    vol.frames_integrated = int(header.get("frames_integrated", 0))
    # Volumes written before the view priors existed have none (zeros: no prior).
    for key in VIEW_SUMS:
        setattr(vol, key, np.asarray(header.get(key, (0.0, 0.0, 0.0)), np.float64))
    return vol


def _merge_rows(
    keys_a: np.ndarray, keys_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sorted union of two unique key sets, and where each input's keys land in it."""
    union = np.union1d(keys_a, keys_b)
    return union, np.searchsorted(union, keys_a), np.searchsorted(union, keys_b)


def _add_rows(n: int, rows_a, a: np.ndarray, rows_b, b: np.ndarray) -> np.ndarray:
    # Each input's rows are unique, so plain fancy-index assignment and += are exact sums.
    out = np.zeros((n, *a.shape[1:]), dtype=np.result_type(a, b))
    out[rows_a] = a
    out[rows_b] += b
    return out


def merge_volume_arrays(
    a: tuple[dict, dict[str, np.ndarray]], b: tuple[dict, dict[str, np.ndarray]]
) -> tuple[dict, dict[str, np.ndarray]]:
    """Add two volumes given as :func:`volume_to_arrays` output, without building either.

    The same sums as :meth:`Volume.merge_`, computed on the arrays (sorted-key unions and
    row-wise adds), so a reduction step costs a few array passes instead of two volume
    rebuilds. The result's blocks are in sorted key order.
    """
    (ha, xa), (hb, xb) = a, b
    geometry = ("voxel_size_m", "trunc_voxels", "block_voxels")
    if any(ha["config"][k] != hb["config"][k] for k in geometry):
        raise InsituError(
            "cannot merge volumes with (voxel, trunc, block) "
            f"{[ha['config'][k] for k in geometry]} and {[hb['config'][k] for k in geometry]}"
        )
    if ha["channels"] != hb["channels"]:
        raise InsituError("cannot merge volumes with different channels")
    nvox = int(ha["config"]["block_voxels"]) ** 3

    def keys(x) -> np.ndarray:
        return pack_keys_torch(torch.from_numpy(np.ascontiguousarray(x["block_coords"]))).numpy()

    union, ra, rb = _merge_rows(keys(xa), keys(xb))
    n = len(union)
    coords = np.empty((n, 3), dtype=np.int32)
    coords[ra] = xa["block_coords"]
    coords[rb] = xb["block_coords"]
    out = {
        "block_coords": coords,
        "tsdf_sum": _add_rows(n, ra, xa["tsdf_sum"], rb, xb["tsdf_sum"]),
        "weight": _add_rows(n, ra, xa["weight"], rb, xb["weight"]),
    }
    for c in ha["channels"]:
        name = c["name"]
        sa, sb, wa, wb = (x[f"{name}.{k}"] for k in ("sum", "weight") for x in (xa, xb))
        if c["pooled"]:
            # Global voxel ids in the merged block order: row * nvox + voxel-in-block.
            va, vb = xa[f"{name}.voxels"], xb[f"{name}.voxels"]
            ga = ra[va // nvox] * nvox + va % nvox
            gb = rb[vb // nvox] * nvox + vb % nvox
            voxels, pa, pb = _merge_rows(ga, gb)
            out[f"{name}.voxels"] = voxels.astype(np.int64)
            out[f"{name}.sum"] = _add_rows(len(voxels), pa, sa, pb, sb)
            out[f"{name}.weight"] = _add_rows(len(voxels), pa, wa, pb, wb)
        else:
            # Dense per-voxel rows, block-major: view them as (blocks, nvox, ...).
            def blocks(x):
                return x.reshape(-1, nvox, *x.shape[1:])

            out[f"{name}.sum"] = _add_rows(n, ra, blocks(sa), rb, blocks(sb)).reshape(
                n * nvox, *sa.shape[1:]
            )
            out[f"{name}.weight"] = _add_rows(n, ra, blocks(wa), rb, blocks(wb)).reshape(
                n * nvox, *wa.shape[1:]
            )
    header = ha | {
        "n_blocks": n,
        "frames_integrated": int(ha.get("frames_integrated", 0))
        + int(hb.get("frames_integrated", 0)),
    }
    for key in VIEW_SUMS:
        header[key] = [
            float(u + v)
            for u, v in zip(ha.get(key, (0.0,) * 3), hb.get(key, (0.0,) * 3), strict=True)
        ]
    return header, out


_MEAN_SUFFIX = ".mean"


def _write_npz_deflating(path: Path, arrays: dict[str, np.ndarray], *, keep_stored: str) -> None:
    """An ``.npz`` (what ``np.load`` reads) whose members are deflated, except those ending in
    ``keep_stored``: fp16 feature means shrink by under 10% at 10x the write time, while
    geometry, colour, weights and indices (mostly zeros and small integers) shrink 4-10x."""
    with zipfile.ZipFile(path, "w", allowZip64=True) as zf:
        for name, arr in arrays.items():
            kind = zipfile.ZIP_STORED if name.endswith(keep_stored) else zipfile.ZIP_DEFLATED
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = kind
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(arr), allow_pickle=False)


def compact_arrays(
    header: dict, arrays: dict[str, np.ndarray]
) -> tuple[dict, dict[str, np.ndarray]]:
    """The compact layout of :func:`volume_to_arrays` output: each pooled channel's sums
    become fp16 means (``NAME.mean``); weights, geometry and dense channels are unchanged."""
    out = dict(arrays)
    for c in header["channels"]:
        if c["pooled"]:
            name = c["name"]
            s, w = out.pop(f"{name}.sum"), arrays[f"{name}.weight"]
            mean = s / np.where(w > 0, w, 1).astype(np.float32)[:, None]
            out[f"{name}{_MEAN_SUFFIX}"] = mean.astype(np.float16)
    return header | {"format_version": 2, "pooled": "mean_fp16"}, out


def _expand_compact(header: dict, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = dict(arrays)
    for c in header["channels"]:
        if c["pooled"]:
            name = c["name"]
            mean, w = out.pop(f"{name}{_MEAN_SUFFIX}"), arrays[f"{name}.weight"]
            out[f"{name}.sum"] = mean.astype(np.float32) * w.astype(np.float32)[:, None]
    return out


def save_volume(vol, folder: str | Path, *, compact: bool = False) -> Path:
    """Write ``volume.json`` and ``volume.npz`` into ``folder`` (created if needed).

    ``compact``: the layout versions keep (fp16 pooled means; the rest deflate-compressed),
    under half the exact one; re-extracting from it gives the same scene to fp16 precision.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    header, arrays = volume_to_arrays(vol)
    if compact:
        header, arrays = compact_arrays(header, arrays)
    tmp = folder / "volume.npz.tmp"
    if compact:
        _write_npz_deflating(tmp, arrays, keep_stored=_MEAN_SUFFIX)
    else:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    os.replace(tmp, folder / "volume.npz")
    (folder / "volume.json").write_text(json.dumps(header, indent=2))
    return folder


def load_volume(folder: str | Path, *, device=None):
    """Read a volume written by :func:`save_volume` (no pickle: ``allow_pickle=False``)."""
    folder = Path(folder)
    hpath, apath = folder / "volume.json", folder / "volume.npz"
    for p in (hpath, apath):
        if not p.is_file():
            raise InsituError(f"{p}: file is missing")
    try:
        header = json.loads(hpath.read_text())
    except json.JSONDecodeError as exc:
        raise InsituError(f"{hpath}: invalid JSON ({exc})") from None
    if header.get("format") != FORMAT:
        raise InsituError(f"{hpath}: not an insitu volume header")
    if header.get("format_version", 0) > FORMAT_VERSION:
        raise InsituError(f"{hpath}: written by a newer insitu (format {header['format_version']})")
    try:
        with np.load(apath, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise InsituError(f"{apath}: unreadable array file ({exc})") from None
    try:
        if header.get("pooled") == "mean_fp16":
            arrays = _expand_compact(header, arrays)
        return volume_from_arrays(header, arrays, device=device)
    except KeyError as exc:
        raise InsituError(f"{folder}: {exc} is missing from the volume files") from None
