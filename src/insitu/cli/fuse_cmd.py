"""``insitu fuse``: a capture folder to a TSDF volume and a mesh."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import TYPE_CHECKING

from insitu.cli.common import add_capture_arguments, flag_errors, open_from_args

if TYPE_CHECKING:
    from insitu.fusion import FusionConfig


def add_fusion_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("fusion")
    g.add_argument(
        "--voxel", type=float, default=0.04, metavar="M", help="voxel size in metres (default 0.04)"
    )
    g.add_argument(
        "--trunc", type=float, default=3.0, metavar="V", help="truncation in voxels (default 3)"
    )
    g.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda[:N]")


def fusion_config(args: argparse.Namespace) -> FusionConfig:
    from insitu.fusion import FusionConfig

    with flag_errors():
        return FusionConfig(
            voxel_size_m=args.voxel, trunc_voxels=args.trunc, depth_max_m=args.max_depth
        )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fuse", help="fuse a capture into a TSDF volume and write its mesh")
    add_capture_arguments(p)
    add_fusion_arguments(p)
    p.add_argument(
        "--out", type=Path, default=Path("scene"), help="output folder (default ./scene)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_fuse)


def run_fuse(args: argparse.Namespace) -> int:
    from insitu.fusion import save_volume
    from insitu.fusion.pipeline import fuse_frames
    from insitu.scene.mesh import extract_mesh

    reader = open_from_args(args)
    t0 = time.perf_counter()
    vol, stats = fuse_frames(
        reader,
        fusion_config(args),
        device=args.device,
        total=len(reader),
        progress=not args.no_progress,
    )
    mesh = extract_mesh(vol)
    args.out.mkdir(parents=True, exist_ok=True)
    save_volume(vol, args.out)
    mesh.save(args.out / "mesh.ply")
    mesh.save(args.out / "mesh.glb")
    skipped = reader.skipped.count
    print(
        f"fused {stats.frames} frames ({skipped} skipped{': ' + reader.skipped.summary() if skipped else ''}) "
        f"at {vol.config.voxel_size_m * 100:g} cm: {vol.n_blocks} blocks, "
        f"{vol.observed_voxels():,} observed voxels, mesh {mesh.n_vertices:,} vertices / "
        f"{mesh.n_faces:,} faces; {stats.fuse_ms_per_frame:.1f} ms/frame, "
        f"{time.perf_counter() - t0:.1f} s total -> {args.out}/"
    )
    return 0
