"""Ray backend scaling on RedKitchen: speed-up from 1 to 2 workers, bytes moved per frame.

Fuses the same frames (colour + the encoder's features + class probabilities, the encoder
running inside the workers) with:
- the local backend (this process, all its threads): the peer;
- the Ray backend with 1 worker, then 2 workers (1 CPU each), on a local Ray cluster, or on
  the cluster at ``--address`` (then ``--workers`` sets the larger count);
and prints, per run, the fusion wall time (workers started and the encoder loaded first, so
start-up is excluded), the speed-up of 2 workers over 1, the ratio to the local backend,
and the bytes of partial volumes moved per frame (shard results plus merge results: what
crosses the network when every task lands on another node). Each Ray run's reduced volume is
checked against the local one (largest difference of the TSDF sums).

A second table varies the shard size with 2 workers: larger shards move fewer bytes per
frame (consecutive frames see the same part of the room, so their partials overlap).

Usage: ``python benchmarks/ray_scaling.py [--frames 96] [--stride 4] [--voxel 0.04]
[--encoder bridge:lite0] [--shards 16 32 48] [--address ADDR --workers N]``
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen"


def tsdf_difference(a, b) -> float:
    """Largest |difference| of TSDF sums over blocks of either volume (matched by coordinate)."""
    ka = {tuple(c): i for i, c in enumerate(a.block_coords.numpy())}
    kb = {tuple(c): i for i, c in enumerate(b.block_coords.numpy())}
    if ka.keys() != kb.keys():
        return float("inf")
    keys = list(ka)
    sa = a.tsdf_sum.numpy()[[ka[k] for k in keys]]
    sb = b.tsdf_sum.numpy()[[kb[k] for k in keys]]
    return float(np.abs(sa - sb).max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--voxel", type=float, default=0.04)
    ap.add_argument("--encoder", default="bridge:lite0")
    ap.add_argument("--shard-frames", type=int, default=16, help="shard size of the scaling runs")
    ap.add_argument("--shards", type=int, nargs="*", default=[8, 16, 32, 48])
    ap.add_argument("--address", help="a Ray cluster (default: a local one)")
    ap.add_argument("--workers", type=int, default=2, help="the larger worker count")
    ap.add_argument("--repeats", type=int, default=1, help="runs per configuration (median)")
    args = ap.parse_args()

    from insitu.capture import CaptureOptions
    from insitu.execution import LocalBackend
    from insitu.execution.ray_backend import RayBackend
    from insitu.fusion import FusionConfig
    from insitu.spaces import ProcessOptions, load_vocabulary

    opts = ProcessOptions(
        encoder=args.encoder,
        capture=CaptureOptions(
            max_frames=args.frames, stride=args.stride, color_intrinsics=(525, 525, 314, 238)
        ),
        fusion=FusionConfig(voxel_size_m=args.voxel, depth_max_m=4.0),
        device="cpu",
    )
    vocab = load_vocabulary(None)  # COCO panoptic, 133 classes
    print(
        f"RedKitchen: {args.frames} frames (stride {args.stride}), {args.voxel * 100:g} cm, "
        f"{args.encoder} + {len(vocab)} classes, encoder in the workers (no feature cache)"
    )

    def timed(backend, o=opts):
        # Warm: workers started, encoder loaded, numba compiled (a 1-shard run).
        backend.fuse(
            DATA, replace(o, capture=replace(o.capture, max_frames=2)), vocab, progress=False
        )
        walls, fused = [], None
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fused = backend.fuse(DATA, o, vocab, progress=False)
            walls.append(time.perf_counter() - t0)
        return statistics.median(walls), fused

    local_s, local = timed(LocalBackend())
    n = local.timings.frames
    print(
        f"\n{'run':<22} {'wall s':>8} {'ms/frame':>9} {'vs 1 worker':>12} {'vs local':>9} {'MB/frame':>9} {'max |dTSDF|':>12}"
    )
    print(
        f"{'local (2 threads)':<22} {local_s:8.1f} {1000 * local_s / n:9.0f} {'':>12} {1.0:9.2f} {'-':>9} {'-':>12}"
    )

    init = {} if args.address else {"num_cpus": max(2, args.workers)}
    one_s = None
    for workers in (1, args.workers):
        with RayBackend(
            args.address, workers=workers, shard_frames=args.shard_frames, init_options=init
        ) as rb:
            wall, fused = timed(rb)
        one_s = one_s or wall
        t = fused.timings.extra
        print(
            f"{f'ray, {workers} worker' + ('s' if workers > 1 else ''):<22} {wall:8.1f} {1000 * wall / n:9.0f} "
            f"{one_s / wall:12.2f} {local_s / wall:9.2f} {t['bytes_per_frame'] / 1e6:9.1f} "
            f"{tsdf_difference(fused.volume, local.volume):12.2e}"
        )

    print(f"\nshard size ({args.workers} workers): bytes of partial volumes moved per frame")
    print(f"{'frames/shard':>12} {'shards':>7} {'MB/frame':>9} {'wall s':>8}")
    with RayBackend(args.address, workers=args.workers, init_options=init) as rb:
        timed(rb, replace(opts, capture=replace(opts.capture, max_frames=2)))  # start workers
        for size in args.shards:
            rb.shard_frames = size
            t0 = time.perf_counter()
            fused = rb.fuse(DATA, opts, vocab, progress=False)
            wall = time.perf_counter() - t0
            t = fused.timings.extra
            print(f"{size:>12} {t['shards']:>7} {t['bytes_per_frame'] / 1e6:9.1f} {wall:8.1f}")
    volume_mb = sum(a.nbytes for a in local.volume.to_arrays()[1].values()) / 1e6
    print(
        f"\nthe whole capture's volume: {volume_mb:.0f} MB ({volume_mb / n:.1f} MB per frame if sent once)"
    )


if __name__ == "__main__":
    main()
