"""Helpers of the execution tests: a broken capture, volumes compared voxel by voxel."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import torch

from insitu.fusion.blockindex import pack_keys_torch
from insitu.fusion.channels import POOLED_RTOL

N_FRAMES = 20


def broken_copy(capture: Path, dest: Path, frame: int) -> Path:
    """A copy of ``capture`` whose frame ``frame`` has an unreadable depth image."""
    out = shutil.copytree(capture, dest)
    (out / f"frame-{frame:06d}.depth.png").write_bytes(b"not a png")
    return out


def canonical(vol) -> dict[str, np.ndarray]:
    """A volume's arrays with blocks in key order and pooled rows in voxel order, so that
    volumes built in different orders compare array by array."""
    header, x = vol.to_arrays()
    nvox = vol.nvox
    keys = pack_keys_torch(torch.from_numpy(x["block_coords"])).numpy()
    order = np.argsort(keys)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    out = {"keys": keys[order], "tsdf_sum": x["tsdf_sum"][order], "weight": x["weight"][order]}
    for c in header["channels"]:
        n = c["name"]
        if c["pooled"]:
            v = x[f"{n}.voxels"]
            g = rank[v // nvox] * nvox + v % nvox
            o = np.argsort(g)
            out[f"{n}.voxels"] = g[o]
            out[f"{n}.sum"] = x[f"{n}.sum"][o]
            out[f"{n}.weight"] = x[f"{n}.weight"][o]
        else:
            out[f"{n}.sum"] = x[f"{n}.sum"].reshape(len(keys), nvox, -1)[order]
            out[f"{n}.weight"] = x[f"{n}.weight"].reshape(len(keys), nvox)[order]
    return out


def assert_same_volume(a, b) -> None:
    """Same blocks, same sampled voxels, sums equal up to float32 summation order (pooled
    channels: their means to fp16 precision, ``POOLED_RTOL``, and weights as exact)."""
    assert a.frames_integrated == b.frames_integrated
    ca, cb = canonical(a), canonical(b)
    assert ca.keys() == cb.keys()
    pooled = {f"{n}.sum" for n, ch in a.channels.items() if ch.spec.pooled}
    for name in ca:
        assert ca[name].shape == cb[name].shape, name
        if name == "keys" or name.endswith(".voxels"):
            np.testing.assert_array_equal(ca[name], cb[name], err_msg=name)
        elif name in pooled:
            w = np.maximum(ca[name.replace(".sum", ".weight")][:, None], 1e-12)
            scale = np.abs(cb[name] / w).max()
            np.testing.assert_allclose(
                ca[name] / w, cb[name] / w, rtol=0, atol=POOLED_RTOL * scale, err_msg=name
            )
        else:
            np.testing.assert_allclose(ca[name], cb[name], rtol=1e-5, atol=1e-4, err_msg=name)
