"""In-situ memory on a real capture: the same kitchen scanned twice, the user's teaching kept.

RedKitchen (7-Scenes, ../shared/data) is processed twice into one space with the default
encoder: v000 from every 2nd frame, v001 from every 3rd frame of the same sequence (the
same room, nothing moved, other views). The user is played on v000: the largest objects are
remembered, the two largest touching objects of one class are merged under a name, the
largest object is renamed. Then the space's model is trained, v001 is diffed against v000
and the identities are carried over (what ``insitu diff`` does).

Printed: every remembered object's state (all should be unchanged), whether the object
found on v001 carries its name and label, and the times of training and of the diff, with
the load average beside them.

Usage: ``python benchmarks/insitu_real.py [--frames 300] [--encoder bridge] [--voxel 0.04]``
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen"
COLOR_K = (525, 525, 314, 238)  # RedKitchen's colour camera (see ../shared/data/README.md)
REMEMBER = 6


def load() -> str:
    return f"load {os.getloadavg()[0]:.2f}" if hasattr(os, "getloadavg") else "load n/a"


def touching_pair(scene):
    """The two largest objects of one class whose voxels touch (a user's "these are one")."""
    import numpy as np

    from insitu.scene.geometry import voxel_edges

    vo = np.asarray(scene.voxel_object)
    e = voxel_edges(np.asarray(scene.voxel_coords))
    a, b = vo[e[:, 0]], vo[e[:, 1]]
    pairs = {
        (int(min(x, y)), int(max(x, y))) for x, y in zip(a, b, strict=True) if x != y and x and y
    }
    objs = {o.object_id: o for o in scene.objects if not o.stuff}
    best = None
    for i, j in pairs:
        if i in objs and j in objs and objs[i].class_name == objs[j].class_name:
            size = objs[i].n_voxels + objs[j].n_voxels
            if best is None or size > best[0]:
                best = (size, objs[i], objs[j])
    return None if best is None else sorted(best[1:], key=lambda o: -o.n_voxels)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames of the sequence used")
    ap.add_argument("--encoder", default="bridge")
    ap.add_argument("--voxel", type=float, default=0.04)
    args = ap.parse_args()
    if not DATA.is_dir():
        raise SystemExit(f"{DATA}: RedKitchen is not there (see ../shared/data/README.md)")
    from insitu.capture import CaptureOptions
    from insitu.fusion import FusionConfig
    from insitu.learn.train import TrainConfig
    from insitu.spaces import (
        ProcessOptions,
        carry_over,
        diff_space,
        learn_space,
        open_scene,
        process_capture,
    )
    from insitu.store import Store

    print(f"RedKitchen, frames 0-{args.frames}, {args.encoder}, {args.voxel * 100:g} cm; {load()}")
    with tempfile.TemporaryDirectory() as tmp, Store(Path(tmp) / "data") as store:
        store.create_space("kitchen")
        for stride in (2, 3):
            opts = ProcessOptions(
                encoder=args.encoder,
                capture=CaptureOptions(
                    stride=stride, max_frames=args.frames // stride, color_intrinsics=COLOR_K
                ),
                fusion=FusionConfig(voxel_size_m=args.voxel),
            )
            t0 = time.perf_counter()
            v = process_capture(store, "kitchen", DATA, opts, progress=False)
            n = v.manifest["counts"]["objects"]
            print(
                f"  {v.name}: every {stride} frames, {n} objects in {time.perf_counter() - t0:.0f} s"
            )
        _, scene = open_scene(store, "kitchen", "v000")
        pair = touching_pair(scene)
        taught = []
        if pair:
            store.add_label(
                "kitchen", "v000", "merge", {"keys": [o.key for o in pair], "name": "one thing"}
            )
            taught.append(pair[0].key)
        things = sorted((o for o in scene.objects if not o.stuff), key=lambda o: -o.n_voxels)
        merged_away = {o.key for o in pair[1:]} if pair else set()
        rest = [o for o in things if o.key not in merged_away and o.key not in taught]
        store.add_label("kitchen", "v000", "rename", {"key": rest[0].key, "name": "Joe's thing"})
        taught.append(rest[0].key)
        for o in rest[1 : REMEMBER - len(taught) + 1]:
            store.add_label("kitchen", "v000", "remember", {"key": o.key})
            taught.append(o.key)
        print(f"  taught on v000: {', '.join(taught)} (merged: {[o.key for o in pair or []]})")
        t0 = time.perf_counter()
        res = learn_space(
            store, "kitchen", ["v000"], config=TrainConfig(progress=False, time_budget_s=None)
        )
        print(f"  training: {time.perf_counter() - t0:.1f} s, {res.epochs} epochs; {load()}")
        t0 = time.perf_counter()
        run = diff_space(store, "kitchen", "v000", "v001")
        diff = run.diff
        t_diff = time.perf_counter() - t0
        carried = carry_over(store, run)
        from insitu.learn.actions import replay_applicable

        _, now = open_scene(store, "kitchen", "v001")
        now, pers = replay_applicable(now, store.list_labels("kitchen", "v001"))
        print(f"  diff: {t_diff:.2f} s; {load()}; {len(carried)} labels carried over")
        unchanged = kept = 0
        for o in diff.objects:
            name_now = None
            if o.matched and o.matched in pers.tracked:
                name_now = now.object(o.matched).name
            ok_name = o.matched in pers.tracked and name_now == o.name
            unchanged += o.state == "unchanged"
            kept += ok_name
            print(
                f"    {o.key:18s} {o.name or '':12s} {o.state:9s} -> {o.matched} "
                f"{'+' + str(len(o.parts)) if o.parts else ''} carries over: {ok_name} "
                f"(combined distance {o.evidence['combined'] if o.evidence else '-'})"
            )
        n = len(diff.objects)
        print(
            f"  unchanged {unchanged}/{n}, identity kept {kept}/{n}; new {len(diff.new)} "
            f"(registration residual {1000 * diff.registration.residual_m:.1f} mm)"
        )


if __name__ == "__main__":
    main()
