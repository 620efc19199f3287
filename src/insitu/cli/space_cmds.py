"""``insitu process``, ``query``, ``objects``, ``spaces``: working with stored spaces."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from insitu.cli.common import add_capture_arguments, capture_options
from insitu.cli.fuse_cmd import add_fusion_arguments, fusion_config
from insitu.defaults import DEFAULT_ENCODER, DEFAULT_SHARD_FRAMES, DEFAULT_TEMPLATE
from insitu.errors import ConfigError, NotFound
from insitu.store import Store

# The stages (torch, numba, trimesh) are imported inside the commands that run them, so
# `insitu --help` and argument errors answer without loading them.


def add_data_argument(p: argparse.ArgumentParser, *, inherited: bool = False) -> None:
    """``--data DIR``; ``inherited``: on a sub-command whose parent has it too, so that an
    absent one keeps the parent's value (``insitu spaces --data D rm X``)."""
    p.add_argument(
        "--data",
        type=Path,
        default=argparse.SUPPRESS if inherited else None,
        help="data directory (default: $INSITU_DATA, else the user data folder)",
    )


def add_backend_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("execution")
    g.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local: this process (default); ray: frames sharded over a Ray cluster "
        "(pip install 'insitu[ray]')",
    )
    g.add_argument(
        "--address",
        help="Ray cluster address (ray://HOST:10001, HOST:6379 or auto); default: start a "
        "local cluster on this machine",
    )
    g.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="Ray encoder workers (default: one per GPU, else one per CPU)",
    )
    g.add_argument(
        "--shard-frames",
        type=int,
        metavar="N",
        help=f"frames per Ray shard (default {DEFAULT_SHARD_FRAMES})",
    )


def backend_from_args(args: argparse.Namespace):
    """The backend the execution flags ask for."""
    from insitu.execution import make_backend

    ray_options = {
        k: v
        for k, v in (("workers", args.workers), ("shard_frames", args.shard_frames))
        if v is not None
    }
    if args.backend == "local" and ray_options:
        raise ConfigError("--workers and --shard-frames need --backend ray")
    return make_backend(args.backend, address=args.address, **ray_options)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "process", help="fuse a capture with features and objects into a new version of a space"
    )
    add_capture_arguments(p)
    add_fusion_arguments(p)
    add_data_argument(p)
    p.add_argument(
        "--space", required=True, help="the space the new version goes into (it must exist)"
    )
    p.add_argument(
        "--create",
        action="store_true",
        help="create the space if it does not exist yet (without it a mistyped name is an "
        "error, not a new space)",
    )
    p.add_argument(
        "--encoder",
        default=DEFAULT_ENCODER,
        help=f"encoder spec (default {DEFAULT_ENCODER}; see `insitu models`)",
    )
    p.add_argument("--vocabulary", help="class list file (default: the 133 COCO-panoptic classes)")
    p.add_argument(
        "--cache",
        metavar="DIR",
        help="feature-map cache folder (default: $INSITU_CACHE, else the user cache folder, "
        "~/.cache/insitu/features on Linux); a capture processed again is not re-encoded",
    )
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    p.add_argument(
        "--weights",
        choices=("uniform", "quality"),
        default="uniform",
        help="per-view weights (default uniform, as the paper: quality weights did not help on "
        "synthetic rooms, see benchmarks/view_weights.py)",
    )
    p.add_argument(
        "--objects",
        choices=("segments", "flood"),
        default="segments",
        help="segments: geometry first (structure planes, surface segments, calibrated names; "
        "default); flood: the paper's per-voxel argmax and connected components",
    )
    volume = p.add_mutually_exclusive_group()
    volume.add_argument(
        "--keep-volume",
        action="store_true",
        help="also store the fused volume (compact, about twice the size of the scene), "
        "needed only to re-extract or extend the version later",
    )
    volume.add_argument(
        "--no-volume",
        dest="keep_volume",
        action="store_false",
        help="store the scene only (default): search, objects, labels, learning and diff "
        "need nothing else",
    )
    p.add_argument(
        "--no-object-views",
        action="store_true",
        help="skip encoding each object's best views (faster; objects keep their fused names)",
    )
    add_backend_arguments(p)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run_process)

    q = sub.add_parser("query", help="natural-language search of a space (--out: heat-map mesh)")
    add_data_argument(q)
    q.add_argument("space")
    q.add_argument("text")
    q.add_argument("--version", default="latest", help="version (default latest)")
    q.add_argument("--top", type=int, default=10, help="objects to list (default 10)")
    q.add_argument("--template", default=DEFAULT_TEMPLATE, help="prompt template")
    q.add_argument(
        "--out", type=Path, help="also write the heat-map mesh here, .glb or .ply (default: none)"
    )
    q.add_argument("--json", action="store_true", help="print JSON")
    q.add_argument(
        "--no-server",
        action="store_true",
        help="search in this process even when `insitu serve` runs on this data directory "
        "(by default it is asked: it has the model and the scene loaded)",
    )
    q.set_defaults(func=run_query)

    o = sub.add_parser("objects", help="list the objects of a space's version")
    add_data_argument(o)
    o.add_argument("space")
    o.add_argument("--version", default="latest")
    o.add_argument("--class", dest="class_name", help="only this class")
    o.add_argument("--things", action="store_true", help="leave out walls, floor, ceiling, ...")
    o.add_argument(
        "--export",
        type=Path,
        metavar="DIR",
        help="write each object's mesh (GLB, +Y up) and index.json (key, name, class, box, "
        "centroid) into DIR",
    )
    o.add_argument("--json", action="store_true")
    o.set_defaults(func=run_objects)

    s = sub.add_parser(
        "spaces",
        help="list spaces and their versions (insitu spaces), or delete one (insitu spaces rm)",
    )
    add_data_argument(s)
    s.set_defaults(func=run_spaces)
    actions = s.add_subparsers(dest="action", metavar="ACTION")
    listing = actions.add_parser("list", help="list spaces and their versions (the default)")
    add_data_argument(listing, inherited=True)
    listing.set_defaults(func=run_spaces)
    rm = actions.add_parser(
        "rm", help="delete a space with all its versions, labels, jobs and in-situ model"
    )
    add_data_argument(rm, inherited=True)
    rm.add_argument("space")
    rm.add_argument("--yes", action="store_true", help="delete without asking")
    rm.set_defaults(func=run_spaces_rm)

    vs = sub.add_parser("versions", help="list a space's versions, or delete some")
    vactions = vs.add_subparsers(dest="action", metavar="ACTION", required=True)
    vlist = vactions.add_parser("list", help="a space's versions: when, from what, how much")
    add_data_argument(vlist)
    vlist.add_argument("space")
    vlist.set_defaults(func=run_versions_list)
    vrm = vactions.add_parser(
        "rm", help="delete versions with their objects and labels (numbers are never reused)"
    )
    add_data_argument(vrm)
    vrm.add_argument("space")
    vrm.add_argument("versions", nargs="+", metavar="VERSION", help="vNNN, a number or latest")
    vrm.add_argument("--yes", action="store_true", help="delete without asking")
    vrm.set_defaults(func=run_versions_rm)


def cache_dir_from_args(args: argparse.Namespace) -> str | None:
    """The feature cache ``--cache`` / ``--no-cache`` ask for (default: the user cache)."""
    if args.no_cache:
        if args.cache:
            raise ConfigError("--cache and --no-cache exclude each other")
        return None
    from insitu.models.cache import default_cache_dir

    return str(Path(args.cache).expanduser() if args.cache else default_cache_dir())


def run_process(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from insitu.scene.build import SceneConfig
    from insitu.spaces import ProcessOptions, process_capture

    cfg = fusion_config(args)
    opts = ProcessOptions(
        encoder=args.encoder,
        capture=capture_options(args),
        fusion=replace(cfg, weight_mode=args.weights),
        vocabulary_file=args.vocabulary,
        device=args.device,
        cache_dir=cache_dir_from_args(args),
        scene=SceneConfig(objects=args.objects),
        object_views=not args.no_object_views,
        keep_volume=args.keep_volume,
    )
    store = Store(args.data)
    if not args.create:  # checked before any work; the message names the closest space
        try:
            store.get_space(args.space)
        except NotFound as exc:
            raise NotFound(f"{exc}; to make a new space, add --create") from None
    stages = None if args.no_progress else StageLines(args)
    with backend_from_args(args) as backend:
        v = process_capture(
            store,
            args.space,
            args.capture,
            opts,
            backend=backend,
            progress=not args.no_progress,
            on_progress=stages,
        )
    if stages is not None:
        stages.finish()
    m = v.manifest
    t, c = m["timings"], m["counts"]
    where = ""
    if t.get("backend") == "ray":
        where = (
            f" on {t['workers']} Ray workers ({t['shards']} shards, fusion {t['fuse_wall_s']:.1f} s "
            f"wall, {t['bytes_per_frame'] / 1e6:.1f} MB moved per frame)"
        )
    cache = t.get("feature_cache")
    if cache:
        where += f"; {cache['hits']} of {cache['hits'] + cache['misses']} feature maps from {cache['folder']}"
    print(
        f"{args.space}/{v.name}: {m['capture']['frames_used']} frames "
        f"({m['capture']['frames_skipped']} skipped), {c['objects']} objects, "
        f"{c['vertices']:,} vertices; encode {t['encode_ms_per_frame']:.0f} ms/frame, "
        f"fuse {t['fuse_ms_per_frame']:.1f} ms/frame, scene {t['scene_s']:.1f} s, "
        f"total {t['total_s']:.1f} s{where} -> {v.path}"
    )
    return 0


class StageLines:
    """``insitu process``'s progress on stderr: a line as each stage starts, with the time
    the one before it took (the frames' stage also has its bar)."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.what = {
            "encoder": f"loading encoder {args.encoder}",
            # The image model loads on the first frame not in the feature cache.
            "fuse": "encoding and fusing frames (depth, colour, features, classes; the first "
            "frame to encode also loads the image model)",
            "scene": "meshing and finding objects",
            "views": "encoding each object's best views",
            "save": f"saving the version into space {args.space!r}",
        }
        self.stage: str | None = None
        self.started = 0.0

    def __call__(self, fraction: float, stage: str) -> None:
        if stage == self.stage or stage not in self.what:
            return
        self._took()
        self.stage, self.started = stage, time.perf_counter()
        print(f"{self.what[stage]} ...", file=sys.stderr, flush=True)

    def _took(self) -> None:
        if self.stage is not None:
            took = time.perf_counter() - self.started
            print(f"  {self.stage}: {took:.1f} s", file=sys.stderr, flush=True)

    def finish(self) -> None:
        self._took()
        self.stage = None


def run_query(args: argparse.Namespace) -> int:
    if args.out is None and args.template == DEFAULT_TEMPLATE and not args.no_server:
        from insitu.cli import local_server
        from insitu.store import resolve_data_dir

        data_dir = resolve_data_dir(args.data)
        got = local_server.search(data_dir, args.space, args.version, args.text, args.top)
        if got is not None:
            return _print_query(args, got["version"], got["text"], got["negatives"], got["objects"])
    from insitu.query import QueryConfig
    from insitu.spaces import search

    store = Store(args.data)
    v, scene, res = search(
        store,
        args.space,
        args.text,
        version=args.version,
        config=QueryConfig(template=args.template, top_k=args.top),
    )
    if args.out:
        from insitu.scene.export import scene_mesh

        heat = scene_mesh(scene, relevance=res.relevance)
        heat.save(args.out, colors=res.heat_colors(scene.mesh.colors), up=scene.up)
    objects = [o.to_dict() for o in res.objects]
    _print_query(args, v.name, res.text, res.negatives, objects)
    if args.out and not args.json:
        print(f"heat map -> {args.out}")
    return 0


def _print_query(args, version: str, text: str, negatives: list, objects: list[dict]) -> int:
    """One search's answer, from this process or from a running server alike."""
    if args.json:
        mesh = {"mesh": str(args.out)} if args.out else {}
        out = {"text": text, "negatives": negatives, "objects": objects, "version": version}
        print(json.dumps(out | mesh, indent=2))
        return 0
    print(f'{args.space}/{version}: "{text}" (negatives: {len(negatives)} scene classes)')
    for i, o in enumerate(objects, 1):
        shown = f"{o['name']} ({o['key']})" if o.get("name") else o["key"]
        why = "  (by its name)" if o.get("by_name") else ""
        print(
            f"{i:>3}. {shown:<28} {o['class_name']:<18} score {o['score']:+.3f}  "
            f"relevance {o['relevance']:.2f}{why}"
        )
    return 0


def run_objects(args: argparse.Namespace) -> int:
    from insitu.spaces.process import user_scene

    store = Store(args.data)
    # The objects as the user made them: merges, names and remembered objects applied.
    v, scene, pers = user_scene(store, args.space, args.version)
    objs = scene.objects_where(class_name=args.class_name, things_only=args.things)
    if args.export:
        from insitu.scene.export import export_objects

        index = export_objects(scene, args.export, objects=objs)
        entries = json.loads(index.read_text())["objects"]
        meshed = sum(e["file"] is not None for e in entries)
        small = f" ({len(entries) - meshed} too small to mesh)" if meshed < len(entries) else ""
        exported = (
            f"wrote {meshed} object meshes (GLB, +Y up){small} and {index.name} "
            f"(key, name, class, box, centroid) -> {args.export}/"
        )
        if args.json:  # stdout stays one JSON document
            print(exported, file=sys.stderr)
    if args.json:
        out = []
        for o in objs:
            t = pers.tracked.get(o.key)
            merged = pers.merged.get(o.key, [])
            out.append({**o.to_dict(), "remembered": t is not None, "merged": merged})
        print(json.dumps(out, indent=2))
        return 0
    print(f"{args.space}/{v.name}: {len(objs)} objects")
    if objs:
        rows = [_object_row(o, scene.voxel_size_m, o.key in pers.tracked) for o in objs]
        width = max(28, *(len(r[0]) for r in rows))
        print(f"  {'object':<{width}} {'class':<18} {'voxels':>7}  {'size (cm)':<17} score")
        for shown, class_name, n_voxels, size, score, mark in rows:
            print(f"  {shown:<{width}} {class_name:<18} {n_voxels:>7}  {size:<17} {score}{mark}")
        print("  size: length x width x height of the object's upright box, in cm")
        print("  score: how sure its class is (mean class probability over its voxels, 0-1)")
    if args.export:
        print(exported)
    return 0


def _object_row(o, voxel_size_m: float, remembered: bool) -> tuple:
    """One line of ``insitu objects``: the size of the upright box (about the scene's up;
    else the world-axis bounds), grown by one voxel, since the bounds run through the
    centres of the outermost voxels and a one-voxel-thick patch would measure 0."""
    extent = o.box["size"] if o.box is not None else o.size_m
    size = " x ".join(f"{100 * (float(e) + voxel_size_m):.0f}" for e in extent)
    shown = f"{o.name} ({o.key})" if o.name else o.key
    mark = "  remembered" if remembered else ""
    return shown, o.class_name, o.n_voxels, size, f"{o.score:.2f}", mark


def run_spaces(args: argparse.Namespace) -> int:
    store = Store(args.data)
    spaces = store.list_spaces()
    print(f"data: {store.data_dir}")
    for s in spaces:
        versions = store.list_versions(s.name)
        names = [v.name + (" (+volume)" if _has_volume(v) else "") for v in versions]
        print(f"  {s.name}: {', '.join(names) or 'no versions'}")
    if not spaces:
        print("  no spaces yet (insitu process CAPTURE --space NAME --create)")
    return 0


def _confirmed(args: argparse.Namespace, what: str) -> bool:
    """``--yes``, or a "y" typed at a terminal; anything else deletes nothing."""
    if args.yes:
        return True
    if not sys.stdin.isatty():
        raise ConfigError(f"not deleting {what} without --yes")
    answer = input(f"delete {what}? this cannot be undone [y/N] ")
    return answer.strip().lower() in ("y", "yes")


def run_spaces_rm(args: argparse.Namespace) -> int:
    store = Store(args.data)
    space = store.get_space(args.space)  # NotFound suggests the closest name
    n_labels = sum(
        len(store.list_labels(space.name, v.name)) for v in store.list_versions(space.name)
    )
    what = (
        f"space {space.name!r} ({space.n_versions} versions, {n_labels} labels) in {store.data_dir}"
    )
    if not _confirmed(args, what):
        print("nothing deleted")
        return 1
    store.delete_space(space.name, if_idle=True)  # a server's job under way: refused
    print(f"deleted {what}")
    return 0


def run_versions_list(args: argparse.Namespace) -> int:
    store = Store(args.data)
    space = store.get_space(args.space)
    versions = store.list_versions(space.name)
    print(f"{space.name}: {len(versions)} versions in {space.path}")
    for v in versions:
        counts = v.manifest.get("counts", {})
        volume = ", +volume" if _has_volume(v) else ""
        print(
            f"  {v.name}  {v.created:%Y-%m-%d %H:%M}  {v.capture_name or '-'}: "
            f"{counts.get('objects', '?')} objects, {len(store.list_labels(space.name, v.name))} "
            f"labels{volume}"
        )
    return 0


def run_versions_rm(args: argparse.Namespace) -> int:
    store = Store(args.data)
    space = store.get_space(args.space)
    # All named versions are resolved before any is deleted: a typo deletes nothing.
    versions = list({v.name: v for v in (store.get_version(space.name, n) for n in args.versions)})
    what = f"{space.name} {', '.join(versions)}"
    if not _confirmed(args, what):
        print("nothing deleted")
        return 1
    for name in versions:
        store.delete_version(space.name, name)
    print(f"deleted {what}; {space.name} keeps {len(store.list_versions(space.name))} versions")
    return 0


def _has_volume(version) -> bool:
    return any(name.startswith("volume/") for name in version.manifest.get("files", {}))
