"""In-situ learning: training time, inference time, EdgeConv variants, re-identification F1.

Sections (all on this machine's CPU unless ``--device cuda``):

1. EdgeConv implementations: milliseconds per training step (batch 128, 30-node graphs,
   k = 20) for the textbook form (edge features built per edge, no input projection) and
   for the split / fused forms with the input projected down first; input widths 32 (the
   oracle encoder of the tests) and 512 (CLIP). Variants run round-robin (machine noise
   hits all alike) after a warm-up; the fastest of the repeats is reported (noise only
   adds time), with the median beside it; ratios are against the textbook form in the same
   run.
2. Synthetic day-1 / day-2 rooms (2 moved, 1 removed, 2 added) processed with the oracle
   encoder; the user's teaching is played from the ground truth (fragments merged, every
   object of >= 20 voxels remembered).
3. Training time to the stop rule (95 % + 10 cool-down epochs) for about 10 and for 40
   personalised objects, for the default network and for the paper's (DGCNN's four
   EdgeConv layers, embedding 1024).
4. Inference: milliseconds per object (16 graphs each) on day 2; the whole diff.
5. Re-identification: precision / recall / F1 per state (unchanged, moved, missing, new)
   per room and pooled, and the displacement error of moved objects.
6. The same with the bridge encoder (``bridge:lite0``) when it loads; skipped with a note
   otherwise. Without ``--quick``, also what each node input adds with that encoder
   (features only, + colour, + normals, + offsets with the 3D neighbour graph).

F1 is counted per state from tp / fp / fn; a state with nothing to count in a room (not in
the truth, not predicted) has no F1 ("-") and adds nothing to the pooled counts.

Usage: ``python benchmarks/insitu_learning.py [--seeds 21 7] [--threads N] [--quick] [--skip-bridge]
[--ablation]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

import insitu  # noqa: F401  (before torch: the thread budget, idle OpenMP threads that sleep)

import torch  # isort: skip  (loaded first, torch's threads spin: training 4x slower at load 3)

VOXEL = 0.03
STATES = ("unchanged", "moved", "missing", "new")


def edgeconv_section(device: str, repeats: int) -> None:
    from insitu.learn.model import GraphClassifier, ModelConfig

    print("\n== EdgeConv implementations: ms per training step (batch 128 x 30 nodes, k=20)")
    variants = {
        "textbook (per-edge linear, no projection)": dict(edge_mode="naive", proj_dim=0),
        "split, no projection": dict(edge_mode="split", proj_dim=0),
        "split + projection": dict(edge_mode="split", proj_dim=64),
        "fused + projection (default)": dict(edge_mode="fused", proj_dim=64),
    }
    for edge_dims in ((64, 64, 128, 256), (64, 64)):
        for D in (32, 512):
            x = torch.randn(128, 30, D, device=device)
            y = torch.randint(0, 11, (128,), device=device)
            nets = {}
            for name, kw in variants.items():
                torch.manual_seed(0)
                cfg = ModelConfig(in_dim=D, n_classes=11, edge_dims=edge_dims, **kw)
                net = GraphClassifier(cfg).to(device)
                nets[name] = (net, torch.optim.Adam(net.parameters(), 1e-3))
            times = {n: [] for n in nets}
            for rep in range(repeats + 1):
                for name, (net, opt) in nets.items():
                    t0 = time.perf_counter()
                    loss = torch.nn.functional.cross_entropy(net(x), y)
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                    if device == "cuda":
                        torch.cuda.synchronize()
                    if rep:
                        times[name].append(time.perf_counter() - t0)
            base = min(times["textbook (per-edge linear, no projection)"])
            print(f"  edge_dims={edge_dims} D={D}")
            for name, ts in times.items():
                m = min(ts)
                print(
                    f"    {name:44s} {1000 * m:8.1f} ms (median {1000 * statistics.median(ts):.0f})"
                    f"   x{base / m:5.2f}"
                )


def build_days(
    seed: int, root: Path, *, n_objects: int, encoder_spec: str | None = None, day2: bool = True
):
    """Day-1 / day-2 scenes of one room (oracle encoder, or ``encoder_spec``)."""
    from insitu.capture import open_capture
    from insitu.fusion import FusionConfig
    from insitu.models.segment import ZeroShotSegmenter
    from insitu.models.vocabulary import Vocabulary
    from insitu.pipeline import process_frames
    from insitu.synth import CLASS_NAMES, make_day2, make_room, write_capture
    from insitu.synth.oracle import OracleEncoder

    room = make_room(seed, n_objects=n_objects)
    room2, changes = make_day2(room, seed + 1, n_moved=2, n_removed=1, n_added=2)
    kw = dict(n_frames=30, width=240, height=180)
    cap1 = write_capture(room, root / f"s{seed}-day1", seed=seed, **kw)
    caps = [cap1]
    if day2:
        caps.append(write_capture(room2, root / f"s{seed}-day2", seed=seed + 1, **kw))
    if encoder_spec is None:
        encoder = OracleEncoder(caps, dim=32, cell_px=2)
    else:
        from insitu.models.registry import load_encoder

        encoder = load_encoder(encoder_spec, device="cpu")
    names = tuple(CLASS_NAMES)
    vocab = Vocabulary(names, tuple(n in ("floor", "wall", "ceiling") for n in names))
    segmenter = ZeroShotSegmenter(encoder, vocab)
    t0 = time.perf_counter()
    scenes = [
        process_frames(
            open_capture(c), encoder, segmenter, fusion=FusionConfig(voxel_size_m=VOXEL),
            progress=False,
        )[0]
        for c in caps
    ]  # fmt: skip
    return {
        "room1": room, "room2": room2, "changes": changes, "scene1": scenes[0],
        "scene2": scenes[-1], "process_s": time.perf_counter() - t0,
    }  # fmt: skip


def teach(days: dict, *, n_max: int | None = None, fill: bool = False):
    """Play the user: merge and remember every ground-truth object (up to ``n_max``);
    with ``fill``, also remember further predicted objects (largest first) up to ``n_max``."""
    from insitu.evaluation.reidentification import teach_from_truth
    from insitu.learn.actions import replay

    actions, tracked = teach_from_truth(days["scene1"], days["room1"])
    if n_max is not None:
        actions, tracked = actions[:n_max], dict(list(tracked.items())[:n_max])
    sc, pers = replay(days["scene1"], actions)
    if fill and n_max is not None:
        extra = sorted(
            (o for o in sc.objects if not o.stuff and o.key not in pers.tracked),
            key=lambda o: -o.n_voxels,
        )
        more = [{"action": "remember", "key": o.key} for o in extra[: n_max - len(pers.tracked)]]
        sc, pers = replay(days["scene1"], actions + more)
    return sc, pers, tracked


def train_section(days10: dict, days40: dict | None, device: str, quick: bool) -> dict:
    from insitu.learn.train import TrainConfig, TrainingSource, train_model

    print("\n== Training time to the stop rule (95 % + 10 cool-down epochs)")
    paper = {"edge_dims": (64, 64, 128, 256), "emb_dim": 1024, "head_dims": (512, 256)}
    runs = [("default", {}, days10, None)]
    if days40 is not None:
        runs.append(("default", {}, days40, 40))
    if not quick:
        runs.append(("paper DGCNN (4 EdgeConv, emb 1024)", paper, days10, None))
    out = {}
    for name, mc, days, n in runs:
        sc, pers, _ = teach(days, n_max=n, fill=n is not None)
        cfg = TrainConfig(seed=0, device=device, progress=False, time_budget_s=None)
        t0 = time.perf_counter()
        res = train_model(TrainingSource(sc, pers, "v000"), config=cfg, model_config=mc)
        dt = time.perf_counter() - t0
        fit = res.history[-1]["seconds"]
        print(
            f"  {name:38s} {len(pers.tracked):3d} objects: {dt:6.2f} s total "
            f"({fit:.2f} s training, {dt - fit:.2f} s calibration + memory), "
            f"{res.epochs} epochs, stop: {res.stopped}, accuracy {res.accuracy:.3f}"
        )
        out[(name, len(pers.tracked))] = res
    return out


NODE_INPUTS = {
    "features only": dict(use_color=False, use_normal=False, use_offset=False),
    "+ colour": dict(use_color=True, use_normal=False, use_offset=False),
    "+ colour + normals": dict(use_color=True, use_normal=True, use_offset=False),
    "+ colour + normals + offsets, 3D graph (default)": {},
}
"""Node attribute sets compared by :func:`ablation_section`."""


def reid_section(
    all_days: dict, device: str, label: str, mc: dict | None = None, tc: dict | None = None
) -> dict:
    """Re-identification per room and pooled; returns the pooled per-state scores."""
    from insitu.evaluation.reidentification import pooled_prf, score_diff
    from insitu.learn.diff import diff_versions
    from insitu.learn.reid import identify
    from insitu.learn.train import TrainConfig, TrainingSource, train_model

    print(f"\n== Re-identification, {label}")
    scores = []
    fmt = lambda v: "  -" if v is None else f"{v:.2f}"  # noqa: E731
    for seed, days in all_days.items():
        sc, pers, tracked = teach(days)
        # No time budget: the stop rule ends training, so F1 does not depend on the load.
        cfg = TrainConfig(seed=0, device=device, progress=False, time_budget_s=None, **(tc or {}))
        t0 = time.perf_counter()
        model = train_model(TrainingSource(sc, pers, "v000"), config=cfg, model_config=mc).model
        t_train = time.perf_counter() - t0
        t0 = time.perf_counter()
        ids = identify(model, days["scene2"])
        t_id = time.perf_counter() - t0
        t0 = time.perf_counter()
        d = diff_versions(sc, days["scene2"], model, pers)
        t_diff = time.perf_counter() - t0
        score = score_diff(
            d, days["changes"], tracked, days["scene2"], days["room1"], days["room2"]
        )
        scores.append(score)
        f1 = "  ".join(
            f"{s} {fmt(score[s]['f1'])} ({score[s]['tp']}/{score[s]['fp']}/{score[s]['fn']})"
            for s in STATES
        )
        err = score["displacement_error_m"]
        print(
            f"  room {seed}: {len(tracked)} remembered, {len(days['scene2'].objects)} objects on "
            f"day 2; training {t_train:.1f} s, inference {1000 * t_id / len(ids):.1f} ms/object, "
            f"diff {t_diff:.2f} s (registration residual {1000 * d.registration.residual_m:.1f} mm)"
        )
        print(f"    F1 (tp/fp/fn): {f1}")
        if err:
            print(
                f"    moved: displacement error {', '.join(f'{1000 * v:.0f} mm' for v in err.values())}"
            )
    pooled = pooled_prf(scores, STATES)
    parts = [
        f"{s} P {fmt(v['precision'])} R {fmt(v['recall'])} F1 {fmt(v['f1'])} "
        f"({v['tp']}/{v['fp']}/{v['fn']})"
        for s, v in pooled.items()
    ]
    print("  pooled (tp/fp/fn; '-' = nothing to count): " + "; ".join(parts))
    return pooled


def ablation_section(all_days: dict, device: str, label: str) -> None:
    """What each node input adds: pooled F1 per state for each attribute set."""
    print(f"\n== Node inputs, {label} (pooled F1 per state)")
    rows = {}
    for name, tc in NODE_INPUTS.items():
        rows[name] = reid_section(all_days, device, f"{label}, nodes: {name}", tc=tc)
    print(f"\n  {'nodes':50s} " + " ".join(f"{s:>9s}" for s in STATES))
    for name, pooled in rows.items():
        f1s = [pooled[s]["f1"] for s in STATES]
        vals = " ".join(f"{'-' if v is None else format(v, '.2f'):>9s}" for v in f1s)
        print(f"  {name:50s} {vals}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[21, 7, 3, 42])
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="no paper-architecture rows, no 40")
    ap.add_argument("--skip-bridge", action="store_true")
    ap.add_argument(
        "--ablation", action="store_true", help="node-input comparison also with --quick"
    )
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}, "
        f"load average {load:.2f} on {os.cpu_count()} CPUs"
    )
    edgeconv_section(args.device, args.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        all_days = {s: build_days(s, root, n_objects=10) for s in args.seeds}
        for s, d in all_days.items():
            print(f"  (room {s}: day 1 + day 2 processed in {d['process_s']:.1f} s)")
        days40 = (
            None if args.quick else build_days(args.seeds[0] + 100, root, n_objects=40, day2=False)
        )
        train_section(all_days[args.seeds[0]], days40, args.device, args.quick)
        reid_section(all_days, args.device, "oracle encoder (default network)")
        if not args.quick:
            paper = {"edge_dims": (64, 64, 128, 256), "emb_dim": 1024, "head_dims": (512, 256)}
            reid_section(all_days, args.device, "oracle encoder (paper DGCNN)", paper)
        if args.skip_bridge:
            print("\n== bridge encoder: skipped (--skip-bridge)")
            return
        try:
            bridge = {
                s: build_days(s, root / "bridge", n_objects=10, encoder_spec="bridge:lite0")
                for s in args.seeds
            }
        except Exception as exc:  # any failure to build the encoder or its scenes
            print(f"\n== bridge encoder: skipped ({type(exc).__name__}: {exc})")
            return
        reid_section(bridge, args.device, "bridge:lite0 encoder")
        if args.ablation or not args.quick:
            ablation_section(bridge, args.device, "bridge:lite0")


if __name__ == "__main__":
    np.set_printoptions(precision=3, suppress=True)
    main()
