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
from insitu.store import Store

# insitu.learn and insitu.spaces load torch: imported by the commands that need them.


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
    d.add_argument(
        "--no-carry-over",
        action="store_true",
        help="do not give the objects found in VERSION their names, merges and labels from BASE",
    )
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
    u = acts.add_parser("undo", help="undo an action: by its id, or the version's last one")
    u.add_argument("id", type=int, nargs="?", help="the label id (`label list`); default: the last")
    u.add_argument("--version", help="the version whose last action to undo (default latest)")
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
    from insitu.spaces.labels import act, acted_on, current_objects, undo

    store = Store(args.data)
    if args.label_action == "undo":
        # An id names one action of the space; without one, the version's last is undone.
        version = args.version or (None if args.id is not None else "latest")
        name = store.get_version(args.space, version).name if version else None
        lab = undo(store, args.space, name, args.id)
        print(f"{args.space}: undone label {lab.id} ({lab.action} {json.dumps(lab.payload)})")
        return 0
    v = store.get_version(args.space, args.version)
    if args.label_action == "list":
        labels = store.list_labels(v.space, v.name, include_undone=args.all)
        for lab in labels:
            state = "" if lab.active else "  (undone)"
            print(f"{lab.id:>5}  {lab.action:<9} {json.dumps(lab.payload)}{state}")
        if not labels:
            print(
                f"{v.space}/{v.name} has no labels{'' if args.all else ' (active)'} yet: "
                f"`insitu label {v.space} rename|remember|merge ...` teaches it objects"
            )
        return 0
    lab = act(store, v.space, v.name, args.label_action, _payload(args))
    objects = current_objects(store, v.space, v.name)
    obj = acted_on(objects, lab)
    tracked = sum(o["remembered"] and o["merged_into"] is None for o in objects.values())
    shown = f"{obj['name']} ({obj['key']})" if obj and obj.get("name") else lab.payload
    print(
        f"{v.space}/{v.name}: label {lab.id} {lab.action} {json.dumps(shown)}; "
        f"{tracked} objects remembered"
    )
    return 0


def run_learn(args: argparse.Namespace) -> int:
    from insitu.learn.train import TrainConfig
    from insitu.spaces.learning import learn_space, model_folder

    store = Store(args.data)
    cfg = TrainConfig(
        max_epochs=args.max_epochs,
        time_budget_s=args.budget,
        seed=args.seed,
        device=args.device,
        progress=not args.no_progress,
    )
    res = learn_space(store, args.space, args.versions, fresh=args.fresh, config=cfg)
    model = res.model
    names = ", ".join(e.display for e in model.labels.positives)
    print(
        f"{args.space}: {'fine-tuned' if model.meta.get('fine_tuned') else 'trained'} on "
        f"{', '.join(str(v) for v in model.meta.get('versions', []))} in {res.seconds:.1f} s "
        f"({res.epochs} epochs, accuracy {res.accuracy:.3f}, stop: {res.stopped}); "
        f"{len(model.labels.positives)} objects: {names} -> {model_folder(store, args.space)}"
    )
    return 0


def run_diff(args: argparse.Namespace) -> int:
    from insitu.spaces.learning import carry_over, diff_mesh, diff_space

    store = Store(args.data)
    run = diff_space(store, args.space, args.base, args.version, device=args.device)
    carried = [] if args.no_carry_over else carry_over(store, run)
    if args.out:
        diff_mesh(run).save(args.out)
    if args.json:
        carried_json = [{"id": lab.id, "action": lab.action, **lab.payload} for lab in carried]
        print(json.dumps(run.to_dict() | {"carried_over": carried_json}, indent=2))
        return 0
    print_diff(run, args.space, carried)
    if args.out:
        print(f"mesh -> {args.out}")
    return 0


def print_diff(run, space: str, carried: list) -> None:
    """The diff as the user reads it: one line per remembered object, then the new ones."""
    diff, base, version = run.diff, run.base.name, run.version.name
    reg = diff.registration
    print(
        f"{space}: {version} against {base} (registration residual "
        f"{1000 * reg.residual_m:.1f} mm, moved above {100 * diff.move_threshold_m:.0f} cm)"
    )
    for o in diff.objects:
        where = f" -> {o.matched}" if o.matched else ""
        if o.parts:
            where += f" (+ {len(o.parts)} pieces)"
        extra = ""
        if o.state == "moved":
            extra = f"  moved {100 * float(np.linalg.norm(o.displacement_m)):.0f} cm"
        shown = f"{o.name} ({o.key})" if o.name else o.key
        print(f"  {o.state:<9} {shown:<32}{where}{extra}")
    for n in diff.new:
        parts = f" (+ {len(n.parts)} pieces)" if n.parts else ""
        print(f"  {'new':<9} {n.key:<32} {n.n_voxels} voxels{parts}")
    if carried:
        kept = sum(lab.action == "remember" for lab in carried)
        print(
            f"{version}: {kept} objects keep their names and labels from {base} "
            f"({len(carried)} labels; `insitu label {space} list --version {version}`)"
        )
