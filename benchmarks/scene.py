"""The multimodal scene on RedKitchen: fusion with features, post-processing, size, query latency.

For each voxel size, in a fresh process (so peak RSS is that run's), the capture processed as
``insitu process`` does (:func:`insitu.spaces.process_capture` into a temporary store):
- fusion time per frame with colour + D-dim features + C class probabilities (the encoder's
  maps come from a warm feature cache, so encoding is reported separately);
- post-processing: mesh + surface voxels + objects + per-vertex arrays, object views, saving;
- database size on disk against the dense fp32 grid the paper stores (bounding-box voxels x
  (D + C) x 4 bytes), as a ratio;
- query latency p50 / p95 over 50 different queries, with the text embedding (a new text)
  and without (a text seen before: scoring every vertex and ranking objects only);
- peak RSS, and the peak reached by the end of each stage (models loaded and the first frame
  fused, fusion, scene building, object-centred views, saving, then the searches on the
  stored version), with the load average.

The first run fills the feature cache (reported as the encoder's ms/frame); later runs read it.
Usage: ``python benchmarks/scene.py [--frames 1000] [--voxel 0.04 0.02] [--encoder bridge:lite0]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen"
QUERIES = [
    "a chair",
    "a table",
    "a refrigerator",
    "a microwave",
    "a kettle",
    "a cup",
    "a bottle",
    "a sink",
    "an oven",
    "a toaster",
    "a bowl",
    "a plate",
    "a knife",
    "a spoon",
    "a book",
    "a laptop",
    "a television",
    "a clock",
    "a vase",
    "a plant",
    "a window",
    "a door",
    "a wall",
    "the floor",
    "a cupboard",
    "a drawer",
    "a shelf",
    "a lamp",
    "a phone",
    "a keyboard",
    "things that might be dangerous to babies",
    "something to drink from",
    "where to sit",
    "food",
    "a coffee machine",
    "a trash can",
    "a towel",
    "a box",
    "a bag",
    "a person",
    "a dishwasher",
    "a cutting board",
    "a pan",
    "a pot",
    "fruit",
    "a bin",
    "a mug",
    "a glass",
    "a picture",
    "a radiator",
]


def child(voxel: float, frames: int, encoder_spec: str, cache: str) -> dict:
    # insitu first, as the CLI loads it: its thread budget is in place before torch's
    # OpenMP pool starts (a pool started by torch first spins when idle, and a search timed
    # under other load then measures the contention, not the search).
    from insitu.capture import CaptureOptions
    from insitu.fusion import FusionConfig
    from insitu.pipeline import ProcessOptions
    from insitu.query import SceneSearch
    from insitu.spaces.encoders import loaded_encoder
    from insitu.spaces.process import open_scene, process_capture
    from insitu.store import Store
    from insitu.threads import apply_thread_budget

    apply_thread_budget(2)
    stages: dict[str, float] = {}

    def stage_done(name: str) -> None:
        stages[name] = peak_rss_mb()

    # What `insitu process` runs: the encoder loaded once, fusion, post-processing, object
    # views, the version written; the stages end where the next one reports its start.
    ends = {"scene": "fusion", "done": "scene", "save": "object views"}

    def on_progress(_fraction: float, stage: str) -> None:
        if stage == "fuse" and "models" not in stages and _fraction > 0:
            stage_done("models")  # the encoder and segmenter loaded, the first frame fused
        elif stage in ends:
            stage_done(ends[stage])

    opts = ProcessOptions(
        encoder=encoder_spec,
        capture=CaptureOptions(max_frames=frames, color_intrinsics=(525, 525, 314, 238)),
        fusion=FusionConfig(voxel_size_m=voxel, weight_mode="quality"),
        cache_dir=cache,
    )
    data = Path(tempfile.mkdtemp())
    store = Store(data)
    t0 = time.perf_counter()
    version = process_capture(store, "kitchen", DATA, opts, progress=False, on_progress=on_progress)
    wall = time.perf_counter() - t0
    stage_done("save")
    load = os.getloadavg()[0]
    tm = version.manifest["timings"]
    n = max(1, tm["frames"])
    size = sum(p.stat().st_size for p in version.path.rglob("*") if p.is_file())
    _, scene = open_scene(store, "kitchen")
    c = np.asarray(scene.voxel_coords)
    bbox_voxels = int(np.prod(c.max(0) - c.min(0) + 1))
    dense = bbox_voxels * (scene.feature_dim + len(scene.vocabulary)) * 4
    # The model itself, not the text cache processing used: each query's first time embeds it.
    search = SceneSearch(scene, loaded_encoder(encoder_spec, None))
    search.embed(search.negatives)  # the scene's class names: embedded once per scene
    lat, lat_warm = [], []
    for q in QUERIES:  # first time each text: includes its embedding
        t = time.perf_counter()
        search(q)
        lat.append(time.perf_counter() - t)
    for q in QUERIES:  # text embedding cached: the per-vertex scoring and ranking only
        t = time.perf_counter()
        search(q)
        lat_warm.append(time.perf_counter() - t)
    stage_done("search")
    store.close()
    shutil.rmtree(data)
    return {
        "voxel": voxel,
        "frames": tm["frames"],
        "wall_s": wall,
        "encode_cached_ms": 1000 * tm["encode_s"] / n,
        "fuse_ms": 1000 * tm["fuse_s"] / n,
        "post_s": tm["scene_s"] + tm.get("views_s", 0) + tm["save_s"],
        "scene_s": tm["scene_s"],
        "views_s": tm.get("views_s", 0),
        "save_s": tm["save_s"],
        "db_mb": size / 2**20,
        "dense_mb": dense / 2**20,
        "bbox": (c.max(0) - c.min(0) + 1).tolist(),
        "objects": len(scene.objects),
        "vertices": scene.mesh.n_vertices,
        "surface_voxels": len(c),
        "query_p50_ms": 1000 * float(np.percentile(lat, 50)),
        "query_p95_ms": 1000 * float(np.percentile(lat, 95)),
        "query_warm_p50_ms": 1000 * float(np.percentile(lat_warm, 50)),
        "query_warm_p95_ms": 1000 * float(np.percentile(lat_warm, 95)),
        "peak_rss_mb": peak_rss_mb(),
        "stage_peak_rss_mb": stages,
        "load": load,
    }


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def warm_cache(frames: int, encoder_spec: str, cache: str) -> tuple[int, float]:
    """Encode the frames not in the cache yet; returns (frames encoded, ms per frame)."""
    from tqdm import tqdm

    from insitu.capture import CaptureOptions, open_capture
    from insitu.models import load_encoder

    reader = open_capture(DATA, CaptureOptions(max_frames=frames))
    enc = load_encoder(encoder_spec, cache_dir=cache)
    # A frame at a time: a list of the frames to encode held 2 GB of images, and Linux keeps
    # a process's peak RSS across exec, so the children's stage peaks reported it.
    n, seconds = 0, 0.0
    for k in tqdm(range(len(reader)), desc="encoding (cache warm-up)", unit="frame"):
        f = reader.frame(k)
        if f is None or enc.contains(f.rgb):
            continue
        t = time.perf_counter()
        enc.encode_image_dense(f.rgb)
        seconds += time.perf_counter() - t
        n += 1
    return n, 1000 * seconds / max(1, n)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--voxel", type=float, nargs="+", default=[0.04, 0.02])
    p.add_argument("--encoder", default="bridge:lite0")
    p.add_argument("--cache", default=None, help="feature cache (default: the user cache folder)")
    p.add_argument("--child", type=float, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.cache is None:
        from insitu.models import default_cache_dir

        args.cache = str(default_cache_dir())
    if args.child is not None:
        print(json.dumps(child(args.child, args.frames, args.encoder, args.cache)))
        return
    if not DATA.is_dir():
        sys.exit(f"capture not found: {DATA}")
    n, ms = warm_cache(args.frames, args.encoder, args.cache)
    print(f"RedKitchen, {args.frames} frames, encoder {args.encoder}, 2 CPU threads")
    print(
        f"encoder: {ms:.0f} ms/frame for {n} frames not yet cached"
        if n
        else "encoder: all frames cached"
    )
    for voxel in args.voxel:
        cmd = [
            sys.executable,
            __file__,
            "--child",
            str(voxel),
            "--frames",
            str(args.frames),
            "--encoder",
            args.encoder,
            "--cache",
            args.cache,
        ]
        r = json.loads(
            subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1]
        )
        print(
            f"{voxel * 100:g} cm: fusion with features {r['fuse_ms']:.1f} ms/frame (cached maps read "
            f"{r['encode_cached_ms']:.1f} ms/frame); post-processing {r['post_s']:.1f} s "
            f"(scene {r['scene_s']:.1f} s, object views {r['views_s']:.1f} s, save "
            f"{r['save_s']:.1f} s); {r['objects']} objects, "
            f"{r['vertices']:,} vertices, {r['surface_voxels']:,} surface voxels"
        )
        print(
            f"    database {r['db_mb']:.0f} MB vs dense fp32 {r['dense_mb']:.0f} MB (grid "
            f"{'x'.join(map(str, r['bbox']))}): ratio {r['db_mb'] / r['dense_mb']:.3f}; peak RSS {r['peak_rss_mb']:.0f} MB"
        )
        print(
            f"    query p50 {r['query_p50_ms']:.1f} ms, p95 {r['query_p95_ms']:.1f} ms (new text, "
            f"embedding included); text cached: p50 {r['query_warm_p50_ms']:.1f} ms, p95 "
            f"{r['query_warm_p95_ms']:.1f} ms"
        )
        by_stage = ", ".join(f"{k} {v:.0f} MB" for k, v in r["stage_peak_rss_mb"].items())
        print(f"    peak RSS by the end of each stage: {by_stage} (load {r['load']:.2f})")
        print(
            f"    peak RSS of processing (everything up to the saved version): "
            f"{r['stage_peak_rss_mb']['save']:.0f} MB"
        )


if __name__ == "__main__":
    main()
