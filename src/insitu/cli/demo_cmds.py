"""``insitu demo`` (the whole pipeline on an embedded synthetic room) and ``insitu eval``."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from insitu.capture import CaptureOptions
from insitu.cli.common import add_capture_arguments, capture_options, flag_errors

DEMO_SPACE = "demo"
DEMO_QUERIES = ("a chair", "a cat", "a cup of coffee", "things that might be dangerous to babies")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="generate a synthetic room (day 1 and 2) and run the pipeline on it"
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("insitu-demo"),
        help="folder for the captures and meshes (default ./insitu-demo)",
    )
    p.add_argument(
        "--data",
        type=Path,
        help="data directory of the demo space (default: $INSITU_DATA, else the user data folder)",
    )
    p.add_argument(
        "--capture", type=Path, help="run on this real capture instead of a synthetic room"
    )
    p.add_argument(
        "--encoder",
        default="bridge:lite0",
        help="encoder spec (default bridge:lite0, the fast offline one)",
    )
    p.add_argument("--seed", type=int, default=7, help="seed of the synthetic room (default 7)")
    p.add_argument(
        "--frames", type=int, default=40, help="frames per synthetic capture (default 40)"
    )
    p.add_argument("--voxel", type=float, default=0.04, help="voxel size in metres (default 0.04)")
    p.add_argument("--max-frames", type=int, help="with --capture: use at most N frames")
    p.add_argument(
        "--space",
        default=DEMO_SPACE,
        help=f"name of the space to make (default {DEMO_SPACE!r}; when it exists already, the "
        "next free name demo-2, demo-3, ... is used unless --replace is given)",
    )
    p.add_argument(
        "--replace",
        action="store_true",
        help="delete an existing space of that name (its versions and labels) and re-make it",
    )
    p.add_argument(
        "--serve", action="store_true", help="then serve the space to the web viewer (Ctrl-C stops)"
    )
    p.add_argument("--port", type=int, default=3291, help="with --serve: TCP port (default 3291)")
    p.set_defaults(func=run_demo)

    e = sub.add_parser(
        "eval", help="metrics of a fused scene against a synthetic capture's ground truth"
    )
    add_capture_arguments(e)
    e.add_argument(
        "--scene",
        type=Path,
        required=True,
        help="folder written by `insitu fuse`, or a version folder",
    )
    e.add_argument("--json", type=Path, help="also write the metrics to this JSON file")
    e.add_argument("--day2", type=Path, help="a day-2 capture of the same room (re-identification)")
    e.add_argument("--day2-scene", type=Path, help="the processed day-2 scene (a version folder)")
    e.set_defaults(func=run_eval)


def run_demo(args: argparse.Namespace) -> int:
    from insitu.fusion import FusionConfig
    from insitu.spaces import ProcessOptions, process_capture, search
    from insitu.store import Store

    t0 = time.perf_counter()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.capture is None:
        day1, day2 = _synthetic_captures(out, args.seed, args.frames)
        captures, options = [day1, day2], CaptureOptions()
    else:
        captures, options = [args.capture], CaptureOptions(max_frames=args.max_frames)
    store = Store(args.data)
    space = demo_space_name(store, args.space, replace=args.replace)
    with flag_errors():
        fusion = FusionConfig(voxel_size_m=args.voxel)
    opts = ProcessOptions(
        encoder=args.encoder,
        capture=options,
        fusion=fusion,
        cache_dir=str(out / "feature-cache"),
    )
    versions = []
    for cap in captures:
        print(f"processing {cap} into space {space!r} ({args.encoder}, {args.voxel * 100:g} cm)")
        v = process_capture(store, space, cap, opts)
        t, c = v.manifest["timings"], v.manifest["counts"]
        print(
            f"  {space}/{v.name}: {c['objects']} objects, {c['vertices']:,} vertices; encode "
            f"{t['encode_ms_per_frame']:.0f} ms/frame, fuse {t['fuse_ms_per_frame']:.1f} ms/frame, "
            f"scene {t['scene_s']:.1f} s"
        )
        versions.append(v)
    first = versions[0]
    for name in ("mesh.ply", "mesh.glb"):
        (out / name).write_bytes((first.path / name).read_bytes())
    for text in DEMO_QUERIES:
        _, _, res = search(store, space, text, version=first.name)
        top = ", ".join(f"{o.key} ({o.relevance:.2f})" for o in res.objects[:3])
        print(f'  query "{text}": {top}')
    if len(versions) == 2:
        _teach_and_diff(store, space, versions[0].name, versions[1].name)
    if args.capture is None:
        from insitu.evaluation import evaluate

        report = evaluate(
            captures[0], first.path, day2_capture=captures[1], day2_scene_dir=versions[1].path
        )
        (out / "eval-day1.json").write_text(report.to_json())
        print("evaluation against the ground truth (re-identification: day 2 vs day 1):")
        print(report.table())
    print(
        f"demo done in {time.perf_counter() - t0:.1f} s; meshes in {out}/, space {space!r} in {store.data_dir}"
    )
    if args.serve:
        return _serve(store.data_dir, args.port, args.encoder)
    print(f"to search, label and see the diff in the browser: insitu serve --data {store.data_dir}")
    return 0


DEMO_REMEMBERED = 5
"""Objects the demo's user remembers on day 1 (the largest things)."""


def _teach_and_diff(store, space: str, day1: str, day2: str) -> None:
    """Play a user on day 1 (remember the largest objects, name one), train the space's
    in-situ model, diff day 2 against day 1 and carry the names over."""
    from insitu.cli.learn_cmds import print_diff
    from insitu.learn.train import TrainConfig
    from insitu.spaces import carry_over, diff_space, learn_space, open_scene

    _, scene = open_scene(store, space, day1)
    things = sorted(
        (o for o in scene.objects if not o.stuff), key=lambda o: o.n_voxels, reverse=True
    )[:DEMO_REMEMBERED]
    if not things:
        print("  day 1 has no objects to remember: no in-situ learning in this demo")
        return
    first = things[0]
    store.add_label(space, day1, "rename", {"key": first.key, "name": f"my {first.class_name}"})
    for o in things[1:]:
        store.add_label(space, day1, "remember", {"key": o.key})
    print(
        f"remembering {len(things)} objects of {space}/{day1}: "
        f"{', '.join(o.key for o in things)} (and naming {first.key} 'my {first.class_name}')"
    )
    res = learn_space(store, space, [day1], config=TrainConfig(progress=False))
    print(f"  in-situ model trained in {res.seconds:.1f} s ({res.epochs} epochs)")
    diff, _, _ = diff_space(store, space, day1, day2)
    carried = carry_over(store, space, day1, day2, diff)
    print_diff(diff, space, day1, day2, carried)


def demo_space_name(store, wanted: str, *, replace: bool) -> str:
    """The space the demo makes: ``wanted`` if it is free; with ``replace`` an existing one is
    deleted first (said so); else the next free ``wanted-2``, ``wanted-3``, ... (a user's
    space is never deleted without being asked to)."""
    from insitu.store import check_space_name

    check_space_name(wanted)
    existing = {s.name.lower(): s for s in store.list_spaces()}
    if wanted.lower() not in existing:
        return wanted
    if replace:
        old = existing[wanted.lower()]
        print(
            f"--replace: deleting the space {old.name!r} ({old.n_versions} versions) to re-make it"
        )
        store.delete_space(old.name)
        return wanted
    n = 2
    while f"{wanted}-{n}".lower() in existing:
        n += 1
    print(
        f"a space {wanted!r} exists already in {store.data_dir} and is kept; making "
        f"{wanted}-{n} instead (--replace re-makes {wanted!r}, --space NAME picks a name)"
    )
    return f"{wanted}-{n}"


def _viewer_settings(data_dir: Path, port: int, encoder: str):
    from insitu.server.auth import resolve_token
    from insitu.server.settings import ServerSettings

    settings = ServerSettings(data=data_dir, port=port, encoder=encoder)
    token, _ = resolve_token(settings)
    return settings, token


def _serve(data_dir: Path, port: int, encoder: str) -> int:
    import uvicorn

    from insitu.server import create_app

    settings, token = _viewer_settings(data_dir, port, encoder)
    print(f"web viewer: http://127.0.0.1:{port}/  token: {token}")
    print(f"(the token is kept in {settings.token_path}; Ctrl-C stops the server)")
    uvicorn.run(create_app(settings), host="127.0.0.1", port=port, log_level="warning")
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
    return paths["day1"], paths["day2"]


def run_eval(args: argparse.Namespace) -> int:
    from insitu.evaluation import evaluate

    report = evaluate(
        args.capture,
        args.scene,
        options=capture_options(args),
        day2_capture=args.day2,
        day2_scene_dir=args.day2_scene,
    )
    print(report.table())
    if args.json:
        args.json.write_text(report.to_json())
    return 0
