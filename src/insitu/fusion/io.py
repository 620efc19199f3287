"""Saving and loading volumes without pickle: one ``.npz`` of arrays plus a JSON header."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from insitu import __version__
from insitu.errors import InsituError
from insitu.fusion.blockindex import pack_keys_torch
from insitu.fusion.config import ChannelSpec, FusionConfig

FORMAT = "insitu-volume"
FORMAT_VERSION = 1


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
    }
    return header, arrays


def volume_from_arrays(header: dict, arrays: dict[str, np.ndarray], *, device=None):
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
    return vol


def save_volume(vol, folder: str | Path) -> Path:
    """Write ``volume.json`` and ``volume.npz`` into ``folder`` (created if needed)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    header, arrays = volume_to_arrays(vol)
    tmp = folder / "volume.npz.tmp"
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
    except (OSError, ValueError) as exc:
        raise InsituError(f"{apath}: unreadable array file ({exc})") from None
    return volume_from_arrays(header, arrays, device=device)
