"""``insitu demo`` (the whole pipeline on an embedded synthetic room) and ``insitu eval``."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from insitu.capture import CaptureOptions
from insitu.cli.common import add_capture_arguments, capture_options, flag_errors
from insitu.defaults import DEMO_SEED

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
    p.add_argument(
        "--seed",
        type=int,
        default=DEMO_SEED,
        help=f"seed of the synthetic room (default {DEMO_SEED})",
    )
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
        from insitu.synth.demo import demo_captures

        made = demo_captures(out, args.seed, args.frames)
        print(f"synthetic room (seed {args.seed}): {made.summary()} -> {out / 'captures'}/")
        day1, day2 = made.day1, made.day2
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


def _teach_and_diff(store, space: str, day1: str, day2: str) -> None:
    """Play the demo's user on day 1, train, diff day 2 and carry the names over
    (:func:`insitu.spaces.demo.play_demo_user`), printing each step."""
    from insitu.cli.learn_cmds import print_diff
    from insitu.spaces.demo import play_demo_user

    user = play_demo_user(store, space, day1, day2)
    if not user.remembered:
        print("  day 1 has no objects to remember: no in-situ learning in this demo")
        return
    ((key, name),) = user.named.items()
    print(
        f"remembered {len(user.remembered)} objects of {space}/{day1}: "
        f"{', '.join(user.remembered)} (and named {key} {name!r})"
    )
    res = user.training
    print(f"  in-situ model trained in {res.seconds:.1f} s ({res.epochs} epochs)")
    print_diff(user.run, space, user.carried)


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
