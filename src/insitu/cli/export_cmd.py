"""``insitu export``: a version as files other tools open (GLB +Y up, PLY +Z up)."""

from __future__ import annotations

import argparse
from pathlib import Path

from insitu.cli.space_cmds import add_data_argument
from insitu.store import Store


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="write a version's mesh (GLB and PLY with class and object ids), its objects "
        "(one GLB each, index.json) and optionally its surface voxels (PLY point cloud)",
    )
    add_data_argument(p)
    p.add_argument("space")
    p.add_argument("--version", default="latest")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write into")
    p.add_argument("--points", action="store_true", help="also points.ply: the surface voxels")
    p.add_argument(
        "--features", action="store_true", help="with --points: each voxel's feature vector too"
    )
    p.set_defaults(func=run_export)


def run_export(args: argparse.Namespace) -> int:
    # Imported here: the stages load torch, and `insitu --help` must not wait for it.
    from insitu.spaces.process import export_version

    store = Store(args.data)
    v, scene, written = export_version(
        store, args.space, args.out, args.version, points=args.points, features=args.features
    )
    mesh = scene.mesh
    up = "gravity-aligned" if scene.up is not None else "in world axes (no up recorded)"
    print(
        f"{args.space}/{v.name}: {mesh.n_vertices:,} vertices, {len(scene.objects)} objects, {up}"
    )
    for path in written:
        print(f"  {path}")
    return 0
