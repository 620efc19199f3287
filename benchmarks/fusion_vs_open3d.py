"""TSDF + colour integration: insitu's sparse volume vs Open3D's tensor VoxelBlockGrid.

Both engines integrate the same frames, interleaved in one process (so machine noise hits
both alike), with the same voxel size, truncation (3 voxels), block size (8) and depth limit.
Only integration is timed (frame decoding is shared and excluded). Prints, per voxel size:

    2 cm: ours 14.1 ms/frame (median), open3d 15.0 ms/frame ... ratio ours/open3d = 0.94

then mesh extraction from the fused volumes (median of 5 interleaved runs each, and our first
call, which also loads numba's compiled kernels from its cache), the symmetric Chamfer distance
between the two meshes (mean of the two directed mean nearest-neighbour distances between
points sampled on each mesh) and peak RSS; a second run of our engine alone gives its own peak
RSS. The 1-minute load average is printed beside each figure (the machine is shared).

Needs the ``bench`` extra (``pip install -e .[bench]``; Open3D needs the system library
libusb-1.0-0). Usage: ``python benchmarks/fusion_vs_open3d.py [--frames 1000] [--voxel 0.02 0.04]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen"
DEPTH_MAX_M = 4.0
MESH_REPEATS = 5


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_one(voxel: float, frames: int, stride: int, ours_only: bool) -> dict:
    # insitu first, as the CLI loads it: its thread budget is in place before torch's
    # OpenMP pool starts (a pool started by torch first spins when idle, and a search timed
    # under other load then measures the contention, not the search).
    from insitu.capture import CaptureOptions, open_capture
    from insitu.fusion import FusionConfig, Volume
    from insitu.scene import extract_mesh
    from insitu.threads import apply_thread_budget

    apply_thread_budget(2)
    reader = open_capture(DATA, CaptureOptions(max_frames=frames, stride=stride))
    vol = Volume(
        FusionConfig(voxel_size_m=voxel, trunc_voxels=3, depth_max_m=DEPTH_MAX_M), device="cpu"
    )
    o3d_state = None if ours_only else _open3d_grid(voxel)
    t_ours, t_o3d = [], []
    for i, frame in enumerate(reader):
        t0 = time.perf_counter()
        vol.integrate(frame)
        t1 = time.perf_counter()
        if i > 0:  # the first frame pays numba's cache load / compilation
            t_ours.append(t1 - t0)
        if o3d_state is not None:
            # Open3D's fast path takes uint16 millimetres (the capture's own encoding).
            depth_mm = np.rint(frame.depth * 1000).astype(np.uint16)
            t2 = time.perf_counter()
            _open3d_integrate(o3d_state, frame, depth_mm)
            if i > 0:
                t_o3d.append(time.perf_counter() - t2)
    load = os.getloadavg()[0]
    t_mesh, t_o3d_mesh = [], []
    for _ in range(MESH_REPEATS):
        t0 = time.perf_counter()
        mesh = extract_mesh(vol, min_weight=2.0)  # Open3D's weight_threshold=3 on integer weights
        t_mesh.append(time.perf_counter() - t0)
        if o3d_state is not None:
            t0 = time.perf_counter()
            o3d_mesh = o3d_state["vbg"].extract_triangle_mesh(weight_threshold=3.0).to_legacy()
            t_o3d_mesh.append(time.perf_counter() - t0)
    out = {
        "voxel": voxel,
        "frames": len(t_ours) + 1,
        "load_fuse": load,
        "load_mesh": os.getloadavg()[0],
        "ours_ms_median": 1000 * float(np.median(t_ours)),
        "ours_ms_mean": 1000 * float(np.mean(t_ours)),
        "ours_mesh_ms": 1000 * float(np.median(t_mesh)),
        "ours_mesh_first_ms": 1000 * t_mesh[0],
        "ours_vertices": mesh.n_vertices,
        "ours_blocks": vol.n_blocks,
        "ours_volume_mb": vol.nbytes() / 2**20,
    }
    if o3d_state is not None:
        out |= {
            "o3d_ms_median": 1000 * float(np.median(t_o3d)),
            "o3d_ms_mean": 1000 * float(np.mean(t_o3d)),
            "o3d_mesh_ms": 1000 * float(np.median(t_o3d_mesh)),
            "o3d_vertices": len(o3d_mesh.vertices),
            "chamfer_mm": 1000 * _chamfer(mesh, o3d_mesh),
        }
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def _open3d_grid(voxel: float) -> dict:
    import open3d as o3d
    import open3d.core as o3c

    dev = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel,
        block_resolution=8,
        block_count=20000,
        device=dev,
    )
    return {"vbg": vbg, "dev": dev, "o3d": o3d, "o3c": o3c}


def _open3d_integrate(state: dict, frame, depth_mm: np.ndarray) -> None:
    o3d, o3c, vbg = state["o3d"], state["o3c"], state["vbg"]
    depth = o3d.t.geometry.Image(o3c.Tensor(depth_mm))
    color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.rgb)))
    K = o3c.Tensor(frame.K_depth, o3c.float64)
    extrinsic = o3c.Tensor(np.linalg.inv(frame.T_world_cam), o3c.float64)  # world -> camera
    blocks = vbg.compute_unique_block_coordinates(
        depth, K, extrinsic, depth_scale=1000.0, depth_max=DEPTH_MAX_M, trunc_voxel_multiplier=3.0
    )
    vbg.integrate(blocks, depth, color, K, K, extrinsic, 1000.0, DEPTH_MAX_M, 3.0)


def _chamfer(mesh, o3d_mesh, n: int = 200_000) -> float:
    import trimesh
    from scipy.spatial import cKDTree

    a = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    b = trimesh.Trimesh(
        np.asarray(o3d_mesh.vertices), np.asarray(o3d_mesh.triangles), process=False
    )
    rng = np.random.default_rng(0)
    pa = trimesh.sample.sample_surface(a, n, seed=rng)[0]
    pb = trimesh.sample.sample_surface(b, n, seed=rng)[0]
    d_ab = cKDTree(pb).query(pa, workers=2)[0]
    d_ba = cKDTree(pa).query(pb, workers=2)[0]
    return 0.5 * (float(d_ab.mean()) + float(d_ba.mean()))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--voxel", type=float, nargs="+", default=[0.02, 0.04])
    p.add_argument("--child", type=float, help=argparse.SUPPRESS)
    p.add_argument("--ours-only", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child is not None:
        print(json.dumps(run_one(args.child, args.frames, args.stride, args.ours_only)))
        return
    if not DATA.is_dir():
        sys.exit(f"capture not found: {DATA}")
    print(
        f"RedKitchen, {args.frames} frames (stride {args.stride}), trunc 3 voxels, depth <= {DEPTH_MAX_M} m, 2 CPU threads"
    )

    def child(voxel: float, ours_only: bool) -> dict:
        cmd = [
            sys.executable,
            __file__,
            "--child",
            str(voxel),
            "--frames",
            str(args.frames),
            "--stride",
            str(args.stride),
        ]
        cmd += ["--ours-only"] if ours_only else []
        res = subprocess.run(cmd, check=True, capture_output=True, text=True)
        return json.loads(res.stdout.strip().splitlines()[-1])

    for voxel in args.voxel:
        r = child(voxel, ours_only=False)
        alone = child(voxel, ours_only=True)
        cm = f"{voxel * 100:g} cm"
        print(
            f"{cm}: ours {r['ours_ms_median']:.1f} ms/frame (median; mean {r['ours_ms_mean']:.1f}), "
            f"open3d {r['o3d_ms_median']:.1f} ms/frame (median; mean {r['o3d_ms_mean']:.1f}), "
            f"ratio ours/open3d = {r['ours_ms_median'] / r['o3d_ms_median']:.2f} "
            f"(load {r['load_fuse']:.2f})"
        )
        print(
            f"    mesh extraction ours {r['ours_mesh_ms']:.0f} ms (median of {MESH_REPEATS}; first "
            f"call {r['ours_mesh_first_ms']:.0f} ms), open3d {r['o3d_mesh_ms']:.0f} ms, ratio "
            f"ours/open3d = {r['ours_mesh_ms'] / r['o3d_mesh_ms']:.2f} (load {r['load_mesh']:.2f}); "
            f"vertices ours {r['ours_vertices']:,}, open3d {r['o3d_vertices']:,}"
        )
        print(
            f"    chamfer(ours, open3d) = {r['chamfer_mm']:.2f} mm ({r['chamfer_mm'] / (voxel * 1000):.2f} voxel)"
        )
        print(
            f"    peak RSS both engines {r['peak_rss_mb']:.0f} MB; ours alone {alone['peak_rss_mb']:.0f} MB "
            f"(volume {alone['ours_volume_mb']:.0f} MB, {alone['ours_blocks']:,} blocks)"
        )


if __name__ == "__main__":
    main()
