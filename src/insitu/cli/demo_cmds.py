"""``insitu demo`` (the whole pipeline on an embedded synthetic room) and ``insitu eval``."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from insitu.capture import CaptureOptions, open_capture
from insitu.cli.common import add_capture_arguments, capture_options
from insitu.fusion import FusionConfig, save_volume
from insitu.fusion.pipeline import fuse_frames
from insitu.scene.mesh import extract_mesh


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="generate a synthetic room (day 1 and 2) and run the pipeline on it"
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("insitu-demo"),
        help="output folder (default ./insitu-demo)",
    )
    p.add_argument(
        "--capture", type=Path, help="run on this real capture instead of a synthetic room"
    )
    p.add_argument("--seed", type=int, default=7, help="seed of the synthetic room (default 7)")
    p.add_argument(
        "--frames", type=int, default=60, help="frames per synthetic capture (default 60)"
    )
    p.add_argument("--voxel", type=float, default=0.04, help="voxel size in metres (default 0.04)")
    p.add_argument("--max-frames", type=int, help="with --capture: use at most N frames")
    p.set_defaults(func=run_demo)

    e = sub.add_parser(
        "eval", help="metrics of a fused scene against a synthetic capture's ground truth"
    )
    add_capture_arguments(e)
    e.add_argument("--scene", type=Path, required=True, help="folder written by `insitu fuse`")
    e.add_argument("--json", type=Path, help="also write the metrics to this JSON file")
    e.set_defaults(func=run_eval)


def run_demo(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.capture is None:
        day1 = _synthetic_captures(out, args.seed, args.frames)
        options = CaptureOptions()
    else:
        day1, options = args.capture, CaptureOptions(max_frames=args.max_frames)
    reader = open_capture(day1, options)
    print(
        f"fusing {len(reader)} frames of {day1} ({reader.format_name}) at {args.voxel * 100:g} cm"
    )
    vol, stats = fuse_frames(reader, FusionConfig(voxel_size_m=args.voxel), total=len(reader))
    mesh = extract_mesh(vol)
    scene = out / "scene-day1"
    save_volume(vol, scene)
    mesh.save(scene / "mesh.ply")
    mesh.save(scene / "mesh.glb")
    print(
        f"scene: {vol.n_blocks} blocks, {vol.observed_voxels():,} observed voxels, "
        f"mesh {mesh.n_vertices:,} vertices / {mesh.n_faces:,} faces "
        f"({stats.ms_per_frame:.1f} ms/frame) -> {scene}/mesh.ply, mesh.glb"
    )
    if args.capture is None:
        from insitu.evaluation import evaluate

        report = evaluate(day1, scene)
        (out / "eval-day1.json").write_text(report.to_json())
        print("evaluation against the ground truth:")
        print(report.table())
    print(f"demo done in {time.perf_counter() - t0:.1f} s; outputs in {out}/")
    return 0


def _synthetic_captures(out: Path, seed: int, frames: int) -> Path:
    from insitu.synth import SensorEffects, make_day2, make_room, write_capture

    room = make_room(seed, n_objects=12)
    day2, changes = make_day2(room, seed + 1, n_moved=2, n_removed=1, n_added=1)
    effects = SensorEffects.realistic()
    paths = {}
    for name, r, ch in (("day1", room, None), ("day2", day2, changes)):
        paths[name] = out / "captures" / name
        if not (paths[name] / "ground_truth.json").is_file():
            write_capture(
                r,
                paths[name],
                n_frames=frames,
                seed=seed,
                effects=effects,
                changes=ch,
                overwrite=True,
            )
    print(
        f"synthetic room (seed {seed}): {len(room.objects)} objects; day 2 moves "
        f"{sum(c.state == 'moved' for c in changes)}, removes {sum(c.state == 'removed' for c in changes)}, "
        f"adds {sum(c.state == 'added' for c in changes)} -> {out / 'captures'}/"
    )
    return paths["day1"]


def run_eval(args: argparse.Namespace) -> int:
    from insitu.evaluation import evaluate

    report = evaluate(args.capture, args.scene, options=capture_options(args))
    print(report.table())
    if args.json:
        args.json.write_text(report.to_json())
    return 0
