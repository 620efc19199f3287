"""Disk per version: RedKitchen processed into a space as ``insitu process`` does it, without
the fused volume (the default) and with it (``--keep-volume``), against the layout versions had
before (the volume always kept, fp32 sums, uncompressed), measured in the same run.

The encoder's maps come from the feature cache (the first run fills it), so the run measures
fusion, post-processing and writing. Targets for 1000 frames at 4 cm: <= 100 MB per version
without the volume, <= 300 MB with it.

Usage: ``python benchmarks/storage.py [--frames 1000] [--voxel 0.04] [--encoder bridge:lite0]``
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections import defaultdict
from pathlib import Path

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen"
MB = 1e6


def groups(files: dict[str, int]) -> dict[str, int]:
    """Bytes by kind: features, class probabilities, mesh files, other scene arrays, volume."""
    out: dict[str, int] = defaultdict(int)
    for name, size in files.items():
        if name.startswith("volume/"):
            kind = "volume"
        elif name.endswith("features.npy"):
            kind = "features (fp16)"
        elif name == "voxel_probs.npy":
            kind = "class probabilities (fp16)"
        elif name.startswith("mesh"):
            kind = "mesh (ply, glb, arrays)"
        else:
            kind = "other (objects, classes, colours, json)"
        out[kind] += size
    return dict(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--voxel", type=float, default=0.04)
    ap.add_argument("--encoder", default="bridge:lite0")
    ap.add_argument("--cache", help="feature cache (default: the user cache folder)")
    args = ap.parse_args()

    from insitu.capture import CaptureOptions
    from insitu.fusion import FusionConfig, load_volume, save_volume
    from insitu.models import default_cache_dir
    from insitu.spaces import ProcessOptions, open_volume, process_capture
    from insitu.store import Store

    cache = args.cache or str(default_cache_dir())
    print(
        f"RedKitchen, {args.frames} frames, {args.voxel * 100:g} cm, {args.encoder}, cache {cache}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(Path(tmp) / "data")
        sizes = {}
        for keep in (False, True):
            opts = ProcessOptions(
                encoder=args.encoder,
                capture=CaptureOptions(max_frames=args.frames),
                fusion=FusionConfig(voxel_size_m=args.voxel),
                cache_dir=cache,
                keep_volume=keep,
            )
            v = process_capture(store, "rk", DATA, opts, progress=False)
            files = v.manifest["files"]
            sizes[keep] = sum(files.values())
            t = v.manifest["timings"]
            label = "with the volume (--keep-volume)" if keep else "without the volume (default)"
            print(
                f"{label:<34} {sizes[keep] / MB:7.1f} MB  (save {t['save_s']:.1f} s, total "
                f"{t['total_s']:.0f} s, load {os.getloadavg()[0]:.2f})"
            )
            for kind, size in sorted(groups(files).items(), key=lambda kv: -kv[1]):
                print(f"    {kind:<40} {size / MB:7.1f} MB")
        # The peer: the same volume in the exact layout every version used to carry.
        _, volume = open_volume(store, "rk")
        t0 = time.perf_counter()
        exact = save_volume(volume, Path(tmp) / "exact") / "volume.npz"
        exact_s = time.perf_counter() - t0
        before = sizes[False] + exact.stat().st_size + (exact.parent / "volume.json").stat().st_size
        t0 = time.perf_counter()
        load_volume(Path(store.get_version("rk", "latest").path) / "volume")
        load_s = time.perf_counter() - t0
    print(
        f"before (volume always kept, fp32, uncompressed): {before / MB:.1f} MB per version "
        f"(volume save {exact_s:.1f} s); now {sizes[False] / MB:.1f} MB "
        f"({sizes[False] / before:.2f}x), with the volume {sizes[True] / MB:.1f} MB "
        f"({sizes[True] / before:.2f}x; compact volume loads in {load_s:.1f} s)"
    )
    ok = sizes[False] <= 100 * MB and sizes[True] <= 300 * MB
    print(
        f"targets (<= 100 MB without, <= 300 MB with, 1000 frames at 4 cm): {'met' if ok else 'MISSED'}"
    )


if __name__ == "__main__":
    main()
