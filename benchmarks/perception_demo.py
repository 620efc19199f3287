"""Perception on the demo room: objects, instance IoU and search against exact ground truth.

The room ``insitu demo`` makes (seed ``DEMO_SEED``, 12 objects, 40 frames, day 1 only) is
processed like the demo does it (``bridge:lite0`` by default, 4 cm, object views on), and
scored with :func:`insitu.evaluation.evaluate`: predicted thing objects against the 12 GT
objects, instance mean IoU, precision and recall at IoU 0.5, search top-1 (the best-ranked
object for each GT class name is mostly that class) and the heat map's R-precision.

Usage: ``python benchmarks/perception_demo.py [--encoder bridge:lite0] [--keep DIR]
[--rebuild DIR]``. ``--keep DIR`` keeps the captures, the feature cache and the processed
version with its volume in DIR; ``--rebuild DIR`` scores that kept version again, its scene
rebuilt from the saved volume with the current code and its object views encoded again
(no re-fusion: the quick loop when only post-processing changed).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path


def _rebuild(version_dir: Path, capture: Path, encoder_spec: str) -> Path:
    """Re-make the version's scene from its volume with the current code, in place."""
    from insitu.fusion import load_volume
    from insitu.models.registry import load_encoder
    from insitu.pipeline import describe_objects, scene_from_volume
    from insitu.scene.io import load_scene, save_scene
    from insitu.spaces.process import ProcessOptions, _view_frames

    old = load_scene(version_dir)
    volume = load_volume(version_dir / "volume")
    t0 = time.perf_counter()
    scene = scene_from_volume(volume, old.vocabulary, encoder_name=old.encoder_name)
    t1 = time.perf_counter()
    describe_objects(scene, _view_frames(capture, ProcessOptions()), load_encoder(encoder_spec))
    print(f"scene rebuilt in {t1 - t0:.2f} s, object views in {time.perf_counter() - t1:.2f} s")
    del old
    save_scene(scene, version_dir)
    return version_dir


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--encoder", default="bridge:lite0", help="encoder spec (default bridge:lite0)")
    ap.add_argument("--voxel", type=float, default=0.04)
    ap.add_argument("--frames", type=int, default=40, help="frames of the capture (demo: 40)")
    ap.add_argument("--keep", type=Path, help="keep captures, cache and version in DIR")
    ap.add_argument("--rebuild", type=Path, help="rebuild and score the version kept in DIR")
    args = ap.parse_args()

    from insitu.defaults import DEMO_SEED
    from insitu.evaluation import evaluate
    from insitu.fusion import FusionConfig
    from insitu.spaces import ProcessOptions, process_capture
    from insitu.store import Store
    from insitu.synth.demo import demo_captures

    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="insitu-demo-bench-") as tmp_s:
        root = args.rebuild or args.keep or Path(tmp_s)
        made = demo_captures(root, DEMO_SEED, args.frames)
        t0 = time.perf_counter()
        if args.rebuild is not None:
            store = Store(root / "store")
            version = store.get_version("demo", "latest")
            path = _rebuild(version.path, made.day1, args.encoder)
        else:
            opts = ProcessOptions(
                encoder=args.encoder,
                fusion=FusionConfig(voxel_size_m=args.voxel),
                cache_dir=str(root / "feature-cache"),
                keep_volume=True,
            )
            path = process_capture(Store(root / "store"), "demo", made.day1, opts).path
        took = time.perf_counter() - t0
        report = evaluate(made.day1, path).sections
    seg, q = report["segmentation"], report["query"]
    print(
        f"{args.encoder}, demo room (seed {DEMO_SEED}, {made.n_objects} GT objects), "
        f"{took:.1f} s, load {load:.1f}:"
    )
    print(
        f"  objects {seg['predicted_objects']} for {seg['gt_objects_seen']} seen, "
        f"instance mIoU = {seg['mean_iou']:.3f}, precision@0.5 {seg['precision@0.5']:.2f}, "
        f"recall@0.5 {seg['recall@0.5']:.2f}"
    )
    print(
        f"  search top-1 = {q['top1_accuracy']:.2f} over {q['classes']} classes, "
        f"R-precision {q['mean_precision@top']:.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
