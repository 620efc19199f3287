"""Real-room semantic segmentation: ScanNet scene0000_00 through insitu, scored by the kit.

The kit (``../shared/evals/scannet0000``) renders a posed RGB-D capture from ScanNet's labelled
mesh and scores per-point labels against its ground-truth vertices (ScanNet-20). This script:

1. links the capture's colour, depth and pose files (never its ``*.label.png``) into a
   temporary folder, so nothing the system under test reads carries ground truth;
2. processes it with the encoder under test (default ``bridge``) and the 20 ScanNet class
   names as the vocabulary, into a temporary space;
3. writes per-vertex labels two ways: the scene's class per vertex (``class``), and the argmax
   over the 20 class-name searches' heat maps (``search``);
4. scores both with the kit's ``score.py`` (in the kit's own environment) and prints
   ``scannet20 mIoU = X`` for each, beside the share of vertices of the most common class.

The data stays where the kit made it (``$SNET_ROOT``, default ``/tmp/snet``): its licence
forbids copying it into a repository, and no test needs it. When it is missing, the script
says how to create it.

Usage: ``python benchmarks/semantic_scannet.py [--encoder bridge] [--voxel 0.04]
[--version-dir DIR]`` (``--version-dir``: score a version already processed from this capture with ``--keep``,
its scene rebuilt from its saved volume with the current code and its object views encoded
again, skipping the fusion: the quick loop when only post-processing changed).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
KIT = ROOT.parent / "shared" / "evals" / "scannet0000"
SNET = Path(os.environ.get("SNET_ROOT", "/tmp/snet"))
# ScanNet-20 in the kit's index order (common.CLASS_NAMES); prompts use plain words.
CLASSES = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "desk", "curtain", "refrigerator", "shower curtain", "toilet", "sink",
    "bathtub", "other furniture",
)  # fmt: skip
STUFF = ("wall", "floor")


def _missing_data_help() -> str:
    return (
        f"the ScanNet kit's data is missing under {SNET} (set SNET_ROOT to move it).\n"
        f"Create it by following {KIT / 'README.md'}, sections 1 and 2: fetch the source "
        "repository's snapshot, extract the six raw files, make the kit's venv, then run "
        "gt.py and render.py (about 5 minutes). The data must never enter this repository."
    )


def _clean_capture(src: Path, dst: Path) -> Path:
    """Links to everything in ``src`` except the ground-truth label images."""
    dst.mkdir(parents=True)
    for p in src.iterdir():
        if not p.name.endswith(".label.png"):
            (dst / p.name).symlink_to(p)
    return dst


def _process(capture: Path, data: Path, args) -> Path:
    from insitu.fusion import FusionConfig
    from insitu.spaces import ProcessOptions, process_capture
    from insitu.store import Store

    vocab = data / "scannet20.txt"
    vocab.write_text("".join(f"{n} [stuff]\n" if n in STUFF else f"{n}\n" for n in CLASSES))
    opts = ProcessOptions(
        encoder=args.encoder,
        fusion=FusionConfig(voxel_size_m=args.voxel),
        vocabulary_file=str(vocab),
        cache_dir=args.cache,
        keep_volume=args.keep is not None,
    )
    t0 = time.perf_counter()
    store = Store((args.keep or data) / "store")
    version = process_capture(store, "scannet0000", capture, opts, progress=True)
    t = version.manifest["timings"]
    print(
        f"processed in {time.perf_counter() - t0:.1f} s (encode {t['encode_ms_per_frame']:.0f} "
        f"ms/frame, fuse {t['fuse_ms_per_frame']:.1f} ms/frame, scene {t['scene_s']:.2f} s)"
    )
    return version.path


def _rebuilt_scene(version_dir: Path, capture: Path, encoder_spec: str):
    """The version's scene rebuilt from its saved volume with the current code, its object
    views chosen and encoded again from ``capture`` (as processing does)."""
    from insitu.fusion import load_volume
    from insitu.models.registry import load_encoder
    from insitu.pipeline import describe_objects, scene_from_volume
    from insitu.scene.io import load_scene
    from insitu.spaces.process import ProcessOptions, _view_frames

    old = load_scene(version_dir)
    volume = load_volume(version_dir / "volume")
    t0 = time.perf_counter()
    scene = scene_from_volume(volume, old.vocabulary, encoder_name=old.encoder_name)
    t1 = time.perf_counter()
    describe_objects(scene, _view_frames(capture, ProcessOptions()), load_encoder(encoder_spec))
    print(
        f"scene rebuilt from the saved volume in {t1 - t0:.2f} s, object views in "
        f"{time.perf_counter() - t1:.2f} s"
    )
    return scene


def _labels(scene, encoder_spec: str) -> dict[str, np.ndarray]:
    from insitu.models.registry import load_encoder
    from insitu.query import SceneSearch

    names = list(scene.vocabulary.names)
    if names != list(CLASSES):
        sys.exit(f"the scene's vocabulary is not ScanNet-20 in the kit's order: {names}")
    by_class = np.asarray(scene.vertex_class, dtype=np.int64)
    search = SceneSearch(scene, load_encoder(encoder_spec))
    t0 = time.perf_counter()
    heat = np.stack([search(n).z for n in CLASSES], axis=1)  # (V, 20)
    ms = 1000 * (time.perf_counter() - t0) / len(CLASSES)
    print(f"20 searches: {ms:.1f} ms each (text embedding included)")
    has_feature = scene.has_feature(scene.vertex_cell)
    by_search = np.where(has_feature, np.nan_to_num(heat, nan=-np.inf).argmax(1), -1)
    return {"class": by_class, "search": by_search}


def _score(xyz: np.ndarray, labels: np.ndarray, tmp: Path, name: str, python: str) -> dict:
    pred = tmp / f"pred_{name}.npz"
    out = tmp / f"score_{name}.json"
    np.savez(pred, xyz=xyz.astype(np.float32), label=labels.astype(np.int64))
    run = subprocess.run(
        [python, str(KIT / "score.py"), str(pred), "--json", str(out)],
        cwd=KIT,
        capture_output=True,
        text=True,
        env=os.environ | {"SNET_ROOT": str(SNET), "PYTHONDONTWRITEBYTECODE": "1"},
    )
    if run.returncode != 0:
        sys.exit(f"score.py failed:\n{run.stdout}\n{run.stderr}")
    result = json.loads(out.read_text())
    m = re.search(r"scannet20[^\n]*mIoU\s+([0-9.]+)", run.stdout)
    result["stdout"] = run.stdout
    result["miou"] = float(m.group(1)) if m else float("nan")
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--encoder", default="bridge", help="encoder spec (default bridge)")
    ap.add_argument("--voxel", type=float, default=0.04, help="voxel size in metres")
    ap.add_argument("--cache", default=None, help="feature cache folder (default: the user's)")
    ap.add_argument("--version-dir", type=Path, help="rebuild and score this processed version")
    ap.add_argument(
        "--keep", type=Path, help="keep the processed version and its volume in DIR/store"
    )
    ap.add_argument(
        "--python",
        default=str(SNET / "venv" / "bin" / "python"),
        help="the kit's Python (numpy, scipy, plyfile; default $SNET_ROOT/venv/bin/python)",
    )
    ap.add_argument("--verbose", action="store_true", help="print score.py's full output")
    args = ap.parse_args()
    if not (SNET / "capture").is_dir() or not (SNET / "gt_vertices.npz").is_file():
        print(_missing_data_help(), file=sys.stderr)
        return 2
    if not Path(args.python).is_file():
        print(
            f"{args.python}: the kit's Python is missing. {_missing_data_help()}", file=sys.stderr
        )
        return 2
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="insitu-scannet-") as tmp_s:
        tmp = Path(tmp_s)
        capture = _clean_capture(SNET / "capture", tmp / "capture")
        if args.version_dir is not None:
            scene = _rebuilt_scene(args.version_dir, capture, args.encoder)
        else:
            from insitu.scene.io import load_scene

            scene = load_scene(_process(capture, tmp, args))
        things = [o for o in scene.objects if not o.stuff]
        print(
            f"{len(scene.objects)} objects ({len(things)} things), {scene.mesh.n_vertices:,} vertices"
        )
        xyz = np.asarray(scene.mesh.vertices)
        for how, labels in _labels(scene, args.encoder).items():
            r = _score(xyz, labels, tmp, how, args.python)
            shares = np.bincount(labels[labels >= 0], minlength=len(CLASSES)) / max(1, len(labels))
            top = int(shares.argmax())
            print(
                f"{args.encoder} by {how:<6}: scannet20 mIoU = {r['miou']:.3f}  "
                f"(largest class {CLASSES[top]!r} on {100 * shares[top]:.0f} % of vertices, "
                f"unlabelled {100 * np.mean(labels < 0):.0f} %; load {load:.1f})"
            )
            if args.verbose:
                print(r["stdout"])
    print("oracle ceiling (the kit's check_capture.py): scannet20 mIoU = 0.977; random: 0.022")
    return 0


if __name__ == "__main__":
    sys.exit(main())
