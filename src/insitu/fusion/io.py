"""Saving and loading volumes without pickle: one ``.npz`` of arrays plus a JSON header.

The arrays and header are the volume's own (:meth:`Volume.to_arrays`,
:meth:`Volume.from_arrays`); this module only lays them out in files. Two layouts, both read
by :func:`load_volume`:

- sums (format 1): every running sum as float32 (``insitu fuse``, Ray partials), pooled
  channels' sums from their fp16 means;
- compact (format 2, the versions that keep their volume): the pooled channels (features,
  class probabilities) as the fp16 means they are fused in, beside their fp32 weights;
  geometry, colour and weights exact and deflate-compressed.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

from insitu.errors import InsituError
from insitu.fusion.volume import ARRAYS_FORMAT, ARRAYS_FORMAT_VERSION, Volume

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


def save_volume(vol: Volume, folder: str | Path, *, compact: bool = False) -> Path:
    """Write ``volume.json`` and ``volume.npz`` into ``folder`` (created if needed).

    ``compact``: the layout versions keep (fp16 pooled means; the rest deflate-compressed),
    under half the exact one; re-extracting from it gives the same scene to fp16 precision.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    header, arrays = vol.to_arrays(compact=compact)
    tmp = folder / "volume.npz.tmp"
    if compact:
        _write_npz_deflating(tmp, arrays, keep_stored=_MEAN_SUFFIX)
    else:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    os.replace(tmp, folder / "volume.npz")
    (folder / "volume.json").write_text(json.dumps(header, indent=2))
    return folder


def load_volume(folder: str | Path, *, device=None) -> Volume:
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
    if header.get("format") != ARRAYS_FORMAT:
        raise InsituError(f"{hpath}: not an insitu volume header")
    if header.get("format_version", 0) > ARRAYS_FORMAT_VERSION:
        raise InsituError(f"{hpath}: written by a newer insitu (format {header['format_version']})")
    try:
        with np.load(apath, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise InsituError(f"{apath}: unreadable array file ({exc})") from None
    try:
        return Volume.from_arrays(header, arrays, device=device)
    except KeyError as exc:
        raise InsituError(f"{folder}: {exc} is missing from the volume files") from None
    except InsituError as exc:
        raise InsituError(f"{apath}: {exc}") from None
