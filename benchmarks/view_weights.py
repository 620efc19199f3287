"""Do per-view quality weights help? ``insitu eval`` metrics with uniform vs quality weights.

Synthetic rooms with realistic sensor effects (depth noise growing with distance, missing
depth at grazing angles, pose jitter), processed with the test-only oracle encoder (features
whose truth is known, so the comparison measures fusion, not an image model), evaluated
against the ground truth. Prints one line per weight mode and room, then the means.

Usage: ``python benchmarks/view_weights.py [--rooms 3] [--voxel 0.03]``
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from insitu.capture import open_capture
from insitu.evaluation import evaluate
from insitu.fusion import FusionConfig
from insitu.models import Vocabulary, ZeroShotSegmenter
from insitu.pipeline import process_frames
from insitu.scene.io import save_scene
from insitu.synth import CLASS_NAMES, SensorEffects, make_room, write_capture
from insitu.synth.oracle import OracleEncoder

METRICS = (
    ("reconstruction", "accuracy_mm"),
    ("reconstruction", "completeness_mm"),
    ("segmentation", "mean_iou"),
    ("query", "mean_precision@top"),
)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rooms", type=int, default=3)
    p.add_argument("--voxel", type=float, default=0.03)
    p.add_argument("--frames", type=int, default=40)
    args = p.parse_args()
    vocab = Vocabulary(
        tuple(CLASS_NAMES), tuple(n in ("floor", "wall", "ceiling") for n in CLASS_NAMES)
    )
    root = Path(tempfile.mkdtemp())
    results: dict[str, list[list[float]]] = {"uniform": [], "quality": []}
    print(
        f"{args.rooms} synthetic rooms, {args.frames} frames 240x180, realistic sensor effects, {args.voxel * 100:g} cm"
    )
    print(f"{'room':>4} {'weights':<8} " + " ".join(f"{m:>20}" for _, m in METRICS))
    for seed in range(args.rooms):
        cap = write_capture(
            make_room(100 + seed, n_objects=10),
            root / f"room{seed}",
            n_frames=args.frames,
            width=240,
            height=180,
            seed=seed,
            effects=SensorEffects.realistic(),
        )
        enc = OracleEncoder(cap, dim=32, cell_px=2)
        for mode in results:
            scene, _, _ = process_frames(
                open_capture(cap),
                enc,
                ZeroShotSegmenter(enc, vocab),
                fusion=FusionConfig(voxel_size_m=args.voxel, weight_mode=mode),
                progress=False,
            )
            out = save_scene(scene, root / f"room{seed}-{mode}")
            rep = evaluate(cap, out, encoder=enc).sections
            row = [float(rep[s][m]) for s, m in METRICS]
            results[mode].append(row)
            print(f"{seed:>4} {mode:<8} " + " ".join(f"{v:>20.4g}" for v in row))
    for mode, rows in results.items():
        print(f"mean {mode:<8} " + " ".join(f"{v:>20.4g}" for v in np.mean(rows, axis=0)))


if __name__ == "__main__":
    main()
