"""``insitu label``, ``learn``, ``diff``: teaching a space its objects and comparing versions.

Labels are the store's action log (one row per action; undo marks it undone). The model is
kept in ``<space folder>/.model/`` (the same place the server uses), swapped in atomically.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from insitu.cli.space_cmds import add_data_argument
from insitu.errors import Conflict, NotFound
from insitu.learn.actions import applicable, check_action, replay, replay_applicable
from insitu.learn.diff import COLORS, diff_colors, diff_versions
from insitu.learn.persist import MODEL_DIR, install_model, load_model
from insitu.learn.train import TrainConfig, train_model, training_sources
from insitu.spaces import open_scene
from insitu.store import Store


def register(sub: argparse._SubParsersAction) -> None:
    _register_label(sub)
    p = sub.add_parser("learn", help="train (or fine-tune) the in-situ model of a space")
    add_data_argument(p)
    p.add_argument("space")
    p.add_argument("--versions", nargs="+", help="versions to learn from (default: all labelled)")
    p.add_argument("--fresh", action="store_true", help="start a new model (no fine-tuning)")
    p.add_argument("--max-epochs", type=int, default=200)
    p.add_argument("--budget", type=float, default=120.0, help="time budget, seconds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda[:N]")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run_learn)

    d = sub.add_parser("diff", help="remembered objects unchanged / moved / missing, and new ones")
    add_data_argument(d)
    d.add_argument("space")
    d.add_argument("base", help="the old version (where objects were remembered)")
    d.add_argument("version", help="the new version")
    d.add_argument("--out", type=Path, help="coloured mesh of the new version (.glb or .ply)")
    d.add_argument("--device", default="auto")
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=run_diff)


def _register_label(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("label", help="merge, rename, remember, forget objects; undo; list")
    add_data_argument(p)
    p.add_argument("space")
    acts = p.add_subparsers(dest="label_action", metavar="ACTION", required=True)

    def action(name: str, help_: str) -> argparse.ArgumentParser:
        a = acts.add_parser(name, help=help_)
        a.add_argument("--version", default="latest", help="version (default latest)")
        a.set_defaults(func=run_label)
        return a

    m = action("merge", "several objects become one (it keeps the first key)")
    m.add_argument("keys", nargs="+")
    m.add_argument("--name", help="personal name of the merged object")
    r = action("rename", "give an object a personal name (the key stays)")
    r.add_argument("key")
    r.add_argument("name")
    action("remember", "track objects as they are").add_argument("keys", nargs="+")
    action("forget", "stop tracking an object").add_argument("key")
    u = acts.add_parser("undo", help="undo a label by its id")
    u.add_argument("id", type=int)
    u.set_defaults(func=run_label)
    ls = action("list", "the version's labels")
    ls.add_argument("--all", action="store_true", help="also the undone ones")


def _payload(args: argparse.Namespace) -> dict:
    a = args.label_action
    if a == "merge":
        return {"keys": args.keys, **({"name": args.name} if args.name else {})}
    if a == "rename":
        return {"key": args.key, "name": args.name}
    if a == "remember":
        return {"keys": args.keys} if len(args.keys) > 1 else {"key": args.keys[0]}
    return {"key": args.key}


def run_label(args: argparse.Namespace) -> int:
    store = Store(args.data)
    if args.label_action == "undo":
        lab = store.undo_label(args.space, args.id)
        print(f"undone label {lab.id} ({lab.action} {json.dumps(lab.payload)})")
        return 0
    v, scene = open_scene(store, args.space, args.version)
    if args.label_action == "list":
        for lab in store.list_labels(args.space, v.name, include_undone=args.all):
            state = "" if lab.active else "  (undone)"
            print(f"{lab.id:>5}  {lab.action:<9} {json.dumps(lab.payload)}{state}")
        return 0
    payload = _payload(args)
    check_action({"action": args.label_action, **payload})
    log = applicable(scene, store.list_labels(args.space, v.name))
    _, pers = replay(scene, [*log, {"action": args.label_action, **payload}])  # checks keys
    lab = store.add_label(args.space, v.name, args.label_action, payload)
    print(
        f"{args.space}/{v.name}: label {lab.id} {lab.action} {json.dumps(payload)}; "
        f"{len(pers.tracked)} objects tracked"
    )
    return 0


def model_dir(store: Store, space: str) -> Path:
    return store.get_space(space).path / MODEL_DIR


def run_learn(args: argparse.Namespace) -> int:
    store = Store(args.data)
    versions = args.versions or [v.name for v in store.list_versions(args.space)]

    def logs():
        for name in versions:
            v, scene = open_scene(store, args.space, name)
            yield v.name, scene, store.list_labels(args.space, v.name)

    sources = training_sources(logs())
    if not sources:
        raise Conflict(f"nothing to learn in {args.space!r}: remember objects first (insitu label)")
    folder = model_dir(store, args.space)
    init = None
    if not args.fresh and (folder / "labels.json").is_file():
        init = load_model(folder, device=args.device)
    cfg = TrainConfig(
        max_epochs=args.max_epochs,
        time_budget_s=args.budget,
        seed=args.seed,
        device=args.device,
        progress=not args.no_progress,
    )
    res = train_model(sources, init=init, config=cfg)
    install_model(res.model, folder)
    names = ", ".join(e.display for e in res.model.labels.positives)
    print(
        f"{args.space}: {'fine-tuned' if init else 'trained'} on {', '.join(s.version for s in sources)}"
        f" in {res.seconds:.1f} s ({res.epochs} epochs, accuracy {res.accuracy:.3f}, "
        f"stop: {res.stopped}); {len(res.model.labels.positives)} objects: {names} -> {folder}"
    )
    return 0


def run_diff(args: argparse.Namespace) -> int:
    store = Store(args.data)
    folder = model_dir(store, args.space)
    if not (folder / "labels.json").is_file():
        raise NotFound(f"space {args.space!r} has no in-situ model: run `insitu learn` first")
    model = load_model(folder, device=args.device)
    b, old_scene = open_scene(store, args.space, args.base)
    v, new_scene = open_scene(store, args.space, args.version)
    old, pers = replay_applicable(old_scene, store.list_labels(args.space, b.name))
    new, _ = replay_applicable(new_scene, store.list_labels(args.space, v.name))
    diff = diff_versions(old, new, model, pers)
    if args.out:
        _write_view(diff, old, new, args.out)
    if args.json:
        print(json.dumps({"base": b.name, "version": v.name, **diff.to_dict()}, indent=2))
        return 0
    reg = diff.registration
    print(
        f"{args.space}: {v.name} against {b.name} (registration residual "
        f"{1000 * reg.residual_m:.1f} mm, moved above {100 * diff.move_threshold_m:.0f} cm)"
    )
    for o in diff.objects:
        where = f" -> {o.matched}" if o.matched else ""
        extra = ""
        if o.state == "moved":
            extra = f"  moved {100 * float(np.linalg.norm(o.displacement_m)):.0f} cm"
        print(f"  {o.state:<9} {o.name or o.key:<28}{where}{extra}")
    for n in diff.new:
        print(f"  {'new':<9} {n.key:<28} {n.n_voxels} voxels")
    if args.out:
        print(f"mesh -> {args.out}")
    return 0


def _write_view(diff, old, new, out: Path) -> None:
    """The new version's mesh in diff colours, with the missing objects' last geometry."""
    from insitu.scene.mesh import Mesh

    view = diff_colors(diff, old, new)
    verts = [np.asarray(new.mesh.vertices, np.float32)]
    faces = [np.asarray(new.mesh.faces, np.int64)]
    cols = [view.vertex_colors]
    n = len(verts[0])
    for m in view.missing:
        verts.append(m["vertices"])
        faces.append(m["faces"] + n)
        cols.append(np.tile(np.array(COLORS["missing"], np.uint8), (len(m["vertices"]), 1)))
        n += len(m["vertices"])
    Mesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(cols)).save(out)
