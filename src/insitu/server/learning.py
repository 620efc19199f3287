"""Server-side glue for in-situ learning: the user's stored actions -> :mod:`insitu.learn`.

- **Training** (:func:`submit_training`): a ``train`` job replays the active labels of every
  version (or of the versions asked for), builds a
  :class:`~insitu.learn.train.TrainingSource` for each version with tracked objects
  (:func:`insitu.learn.train.training_sources`), trains
  (fine-tuning the space's previous model when there is one and it fits the scenes) and
  saves the model into ``<data>/<space>/.model/``.
- **Model files**: written to ``<data>/<space>/.model.tmp-<id>/`` and swapped into place
  (:func:`insitu.learn.persist.install_model`) under the space's write lock (the old folder is renamed to ``.model.old-<id>`` first, then
  removed), so a reader sees either the old model or the new one. Folders whose names start
  with a dot are not versions for the store (its recovery only looks at ``vNNN`` folders),
  and deleting the space deletes its model with it.
- **Diff** (:func:`compute_diff`): the base version's scene with its merges replayed (and
  its personalisation), the later version's scene with its own merges replayed, the model,
  :func:`insitu.learn.diff.diff_versions`. Results are cached (a few) by the versions, their
  active labels and the model's files, so the missing-objects mesh after a diff is cheap.
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from insitu.errors import ConfigError, Conflict, NotFound
from insitu.learn.actions import replay_applicable
from insitu.learn.core import InsituModel
from insitu.learn.diff import Diff, diff_colors, diff_versions
from insitu.learn.persist import MODEL_DIR, install_model, load_model
from insitu.learn.train import TrainConfig, train_model, training_sources
from insitu.scene.mesh import Mesh
from insitu.scene.scene import Scene
from insitu.server.context import ServerContext
from insitu.server.jobs import Reporter
from insitu.store import Job, Version

NOTHING_TO_LEARN = (
    "nothing to learn in space {space!r}: no object is remembered, renamed or merged"
    "{where} (POST .../versions/{{version}}/objects/{{key}}/remember first)"
)


# -- labels -> actions ---------------------------------------------------------------------------


def tracked_versions(ctx: ServerContext, space: str, versions: Iterable[Version]) -> list[str]:
    """Names of the versions with at least one remembered (renamed, merged) object now."""
    from insitu.server.labels import current_objects

    out = []
    for v in versions:
        objects = current_objects(ctx.store, space, v.name).values()
        if any(o["remembered"] and o["merged_into"] is None for o in objects):
            out.append(v.name)
    return out


# -- model files --------------------------------------------------------------------------------


def model_dir(ctx: ServerContext, space: str) -> Path:
    return ctx.store.get_space(space).path / MODEL_DIR


def _model_folder(space_dir: Path) -> Path | None:
    """The complete model folder of a space (``.model``, or the old one of a swap that a
    crash interrupted), or None."""
    main = space_dir / MODEL_DIR
    if (main / "labels.json").is_file():
        return main
    olds = sorted(space_dir.glob(f"{MODEL_DIR}.old-*"), key=lambda p: p.stat().st_mtime)
    for p in reversed(olds):
        if (p / "labels.json").is_file():
            return p
    return None


def read_header(ctx: ServerContext, space: str) -> dict | None:
    """The model's ``labels.json`` (classes, meta), or None when the space has no model."""
    folder = _model_folder(ctx.store.get_space(space).path)
    if folder is None:
        return None
    try:
        return json.loads((folder / "labels.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None


_models: OrderedDict[tuple, InsituModel] = OrderedDict()
_models_lock = threading.Lock()


def _stamp(folder: Path) -> tuple:
    st = (folder / "labels.json").stat()
    return (str(folder.resolve()), st.st_mtime_ns, st.st_size)


def load_space_model(ctx: ServerContext, space: str) -> InsituModel | None:
    """The space's model (cached by its files), or None."""
    folder = _model_folder(ctx.store.get_space(space).path)
    if folder is None:
        return None
    key = _stamp(folder)
    with _models_lock:
        if key in _models:
            _models.move_to_end(key)
            return _models[key]
    try:
        model = load_model(folder, device=ctx.settings.device)
    except NotFound:
        return None
    with _models_lock:
        _models[key] = model
        while len(_models) > 4:
            _models.popitem(last=False)
    return model


def require_model(ctx: ServerContext, space: str) -> InsituModel:
    model = load_space_model(ctx, space)
    if model is None:
        raise Conflict(
            f"space {space!r} has no in-situ model yet: remember objects, then POST "
            f"/spaces/{space}/learn and wait for the job"
        )
    return model


# -- training -------------------------------------------------------------------------------------


def _train_config(ctx: ServerContext, max_epochs: int | None, budget: float | None) -> TrainConfig:
    extra: dict[str, Any] = {}
    if max_epochs is not None:
        extra["max_epochs"] = max_epochs
    if budget is not None:
        extra["time_budget_s"] = budget
    return TrainConfig(device=ctx.settings.device, progress=False, **extra)


def submit_training(
    ctx: ServerContext,
    space: str,
    *,
    versions: list[str] | None = None,
    max_epochs: int | None = None,
    time_budget_s: float | None = None,
) -> Job:
    """Queue the ``train`` job of a space.

    Raises:
        NotFound: unknown space or version.
        Conflict: nothing remembered / renamed / merged (in those versions), or a train job
            of this space is still unfinished.
    """
    sp = ctx.store.get_space(space)
    name = sp.name
    chosen = (
        [ctx.store.get_version(name, v) for v in dict.fromkeys(versions)]
        if versions
        else ctx.store.list_versions(name)
    )
    with ctx.locks.write(name):
        busy = [j.id for j in ctx.store.list_jobs(name) if j.kind == "train" and not j.finished]
        if busy:
            raise Conflict(f"space {name!r} is already training (job {busy[0]}); wait or cancel it")
        todo = tracked_versions(ctx, name, chosen)
        if not todo:
            where = f" on {', '.join(v.name for v in chosen)}" if versions else ""
            raise Conflict(NOTHING_TO_LEARN.format(space=name, where=where))
        config = _train_config(ctx, max_epochs, time_budget_s)
        params = {"versions": todo, "max_epochs": max_epochs, "time_budget_s": time_budget_s}

        def work(report: Reporter) -> dict[str, Any]:
            return _train(ctx, name, sp.created, todo, config, report)

        return ctx.jobs.submit("train", name, work, params=params)


def _train(
    ctx: ServerContext,
    space: str,
    created: datetime,
    versions: list[str],
    config: TrainConfig,
    report: Reporter,
) -> dict[str, Any]:
    report(0.0, "replay")

    def logs():
        for i, name in enumerate(versions):
            v = ctx.store.get_version(space, name)
            yield v.name, ctx.scenes.scene(v), ctx.store.list_labels(space, v.name)
            report(0.05 * (i + 1) / len(versions), "replay")  # once the version is replayed

    sources = training_sources(logs(), tracked_only=True)
    if not sources:
        raise Conflict(NOTHING_TO_LEARN.format(space=space, where=""))
    init = load_space_model(ctx, space)
    fine_tuned = init is not None
    if init is not None:
        try:
            for s in sources:
                init.check_scene(s.scene)
        except ConfigError:
            init, fine_tuned = None, False  # another encoder now: start afresh

    def progress(fraction: float, stage: str) -> None:
        if stage == "done":
            report(0.95, "save")
        else:
            report(0.05 + 0.9 * fraction, stage)

    result = train_model(sources, init=init, config=config, on_progress=progress)
    model = result.model
    trained_at = datetime.now(UTC).isoformat(timespec="seconds")
    model.meta = {**model.meta, "space": space, "trained_at": trained_at, "fine_tuned": fine_tuned}
    report(0.96, "save")
    with ctx.locks.write(space):
        sp = ctx.store.get_space(space)  # NotFound if it was deleted meanwhile
        if sp.created != created:
            raise NotFound(f"space {space!r} was deleted while training")
        install_model(model, sp.path / MODEL_DIR)
    return {
        **result.to_dict(),
        "versions": [s.version for s in sources],
        "fine_tuned": fine_tuned,
        "trained_at": trained_at,
        "positives": [e.display for e in model.labels.positives],
    }


def model_status(ctx: ServerContext, space: str) -> dict[str, Any]:
    """What ``GET /spaces/{space}/model`` answers (see :class:`ModelPublic`)."""
    name = ctx.store.get_space(space).name
    header = read_header(ctx, name)
    if header is None:
        return {"space": name, "trained": False}
    meta = header.get("meta") or {}
    train = meta.get("train") or {}
    classes = [c for c in header.get("labels", []) if c.get("index", 0) > 0]
    return {
        "space": name,
        "trained": True,
        "trained_at": meta.get("trained_at"),
        "versions": meta.get("versions", []),
        "encoder": meta.get("encoder"),
        "fine_tuned": meta.get("fine_tuned"),
        "epochs": train.get("epochs"),
        "accuracy": train.get("accuracy"),
        "stopped": train.get("stopped"),
        "classes": classes,
        "n_classes": sum(1 for c in classes if c.get("active", True)),
    }


# -- diff -----------------------------------------------------------------------------------------


@dataclass
class DiffRun:
    base: Version
    version: Version
    old: Scene
    new: Scene
    diff: Diff
    model_meta: dict


_diffs: OrderedDict[tuple, DiffRun] = OrderedDict()
_diffs_lock = threading.Lock()


def previous_version(ctx: ServerContext, v: Version) -> Version:
    earlier = [x for x in ctx.store.list_versions(v.space) if x.index < v.index]
    if not earlier:
        raise Conflict(f"{v.space}/{v.name} is the first version: there is no base to diff with")
    return earlier[-1]


def compute_diff(ctx: ServerContext, space: str, base: str, version: str) -> DiffRun:
    """Diff of ``version`` against ``base`` (cached by versions, labels and model).

    Raises:
        NotFound: unknown space / version.
        ConfigError: base and version are the same version.
        Conflict: no model yet.
    """
    b = ctx.version(space, base)
    v = ctx.version(b.space, version)
    if b.name == v.name:
        raise ConfigError(f"base and version are both {v.name}: diff two different versions")
    folder = _model_folder(ctx.store.get_space(b.space).path)
    model = require_model(ctx, b.space)
    b_labels = ctx.store.list_labels(b.space, b.name)
    v_labels = ctx.store.list_labels(v.space, v.name)
    key = (
        str(b.path),
        b.created.isoformat(),
        v.name,
        v.created.isoformat(),
        _stamp(folder) if folder is not None else None,
        tuple(lab.id for lab in b_labels),
        tuple(lab.id for lab in v_labels),
    )
    with _diffs_lock:
        if key in _diffs:
            _diffs.move_to_end(key)
            return _diffs[key]
    old, pers = replay_applicable(ctx.scenes.scene(b), b_labels)
    new, _ = replay_applicable(ctx.scenes.scene(v), v_labels)
    diff = diff_versions(old, new, model, pers)
    run = DiffRun(b, v, old, new, diff, dict(model.meta))
    with _diffs_lock:
        _diffs[key] = run
        while len(_diffs) > 8:
            _diffs.popitem(last=False)
    return run


def carry_over(ctx: ServerContext, run: DiffRun) -> list:
    """Log on the run's later version what was taught on its base for every object found
    (:func:`insitu.spaces.carry_over`), under the space's write lock."""
    from insitu.spaces import carry_over as carry

    with ctx.locks.write(run.base.space):
        return carry(ctx.store, run.base.space, run.base.name, run.version.name, run.diff)


def diff_public(run: DiffRun) -> dict[str, Any]:
    meta = run.model_meta
    return {
        "space": run.base.space,
        "base": run.base.name,
        "version": run.version.name,
        "model": {"trained_at": meta.get("trained_at"), "versions": meta.get("versions", [])},
        **run.diff.to_dict(),
    }


def missing_mesh(run: DiffRun) -> tuple[Mesh, list[str]]:
    """The last geometry (base scene, in ``version``'s frame) of the remembered objects
    missing from ``version``, as one red mesh, and their keys.

    Raises:
        NotFound: no remembered object of base is missing (or none has faces).
    """
    missing = [o.key for o in run.diff.by_state("missing")]
    if not missing:
        raise NotFound(
            f"no object remembered on {run.base.space}/{run.base.name} is missing from "
            f"{run.version.name}"
        )
    view = diff_colors(run.diff, run.old, run.new)
    verts, faces, colors, offset = [], [], [], 0
    for m in view.missing:
        f = np.asarray(m["faces"], dtype=np.int64)
        if len(f) == 0:
            continue
        vv = np.asarray(m["vertices"], dtype=np.float32)
        verts.append(vv)
        faces.append(f + offset)
        colors.append(np.tile(np.asarray(m["color"], dtype=np.uint8), (len(vv), 1)))
        offset += len(vv)
    if not faces:
        raise NotFound(
            f"the objects missing from {run.version.name} ({', '.join(missing)}) have no faces "
            f"in the mesh of {run.base.name} (too small to mesh)"
        )
    mesh = Mesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(colors))
    return mesh, missing


__all__ = [
    "MODEL_DIR",
    "carry_over",
    "compute_diff",
    "diff_public",
    "load_space_model",
    "missing_mesh",
    "model_status",
    "previous_version",
    "submit_training",
]
