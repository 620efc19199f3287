"""In-situ learning on a space: its model (found, loaded, trained, installed), the diff of two
versions with it, carrying what the user taught over to the later version, and the missing
objects' mesh. One implementation for the CLI, the server and the Python API.

- **Model files** live in ``<space folder>/.model/``. A new model is written beside it and
  swapped in (:func:`insitu.learn.persist.install_model`); a crash between the two renames
  leaves the previous model as ``.model.old-<id>``, which :func:`model_folder_found` finds.
  Folders starting with a dot are not versions for the store, and deleting the space deletes
  its model with it.
- **Training** replays every version's label log (:func:`insitu.learn.train.training_sources`)
  and fine-tunes the previous model unless it was made with another encoder (then it starts
  afresh).
- **Diff**: each scene with its own version's merges replayed, the model,
  :func:`insitu.learn.diff.diff_versions`. A :class:`DiffCache` keeps a few results by the
  versions, their active labels and the model's files (the server keeps one).
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from insitu.errors import ConfigError, Conflict, NotFound
from insitu.learn.actions import replay_applicable
from insitu.learn.core import InsituModel
from insitu.learn.diff import COLORS, Diff, diff_colors, diff_versions
from insitu.learn.persist import MODEL_DIR, install_model, load_model
from insitu.learn.train import TrainConfig, TrainResult, train_model, training_sources
from insitu.pipeline import ProgressFn
from insitu.scene.io import load_scene
from insitu.scene.mesh import Mesh
from insitu.scene.scene import Scene
from insitu.spaces.labels import apply_labels
from insitu.store import Label, Store, Version

SceneFn = Callable[[Version], Scene]
"""``scene_of(version) -> scene``: how a caller with a scene cache (the server) opens one."""
LockFn = Callable[[str], AbstractContextManager]
"""``write_lock(space)``: the caller's per-space write lock (the server's), or none."""

NOTHING_TO_LEARN = (
    "nothing to learn in space {space!r}: no object is remembered, renamed or merged{where} "
    "(`insitu label SPACE remember KEY`, or POST .../objects/{{key}}/remember)"
)


def _open(v: Version) -> Scene:
    return load_scene(v.path)


def _no_lock(space: str) -> AbstractContextManager:
    return nullcontext()


# -- model files --------------------------------------------------------------------------------


def model_folder(store: Store, space: str) -> Path:
    """Where a space's in-situ model is installed (``<space folder>/.model``)."""
    return store.get_space(space).path / MODEL_DIR


def model_folder_found(store: Store, space: str) -> Path | None:
    """The complete model folder of a space: ``.model``, or the previous one that a crash
    in the middle of a swap left as ``.model.old-<id>``; None when the space has no model."""
    space_dir = store.get_space(space).path
    main = space_dir / MODEL_DIR
    if (main / "labels.json").is_file():
        return main
    olds = sorted(space_dir.glob(f"{MODEL_DIR}.old-*"), key=lambda p: p.stat().st_mtime)
    for p in reversed(olds):
        if (p / "labels.json").is_file():
            return p
    return None


def model_stamp(folder: Path) -> tuple:
    """Identifies a model's files (path, mtime, size of its header) for caches."""
    st = (folder / "labels.json").stat()
    return (str(folder.resolve()), st.st_mtime_ns, st.st_size)


class ModelCache:
    """A few loaded models, by their files' :func:`model_stamp` (a new model is a new key)."""

    def __init__(self, size: int = 4) -> None:
        self.size = size
        self._models: OrderedDict[tuple, InsituModel] = OrderedDict()
        self._lock = threading.Lock()

    def load(self, folder: Path, device: str | None) -> InsituModel:
        key = (*model_stamp(folder), device)
        with self._lock:
            if key in self._models:
                self._models.move_to_end(key)
                return self._models[key]
        model = load_model(folder, device=device)
        with self._lock:
            self._models[key] = model
            while len(self._models) > self.size:
                self._models.popitem(last=False)
        return model


def space_model(
    store: Store, space: str, *, device: str | None = None, cache: ModelCache | None = None
) -> tuple[Path, InsituModel]:
    """The space's in-situ model and the folder it was read from.

    Raises:
        Conflict: the space has no model yet.
    """
    folder = model_folder_found(store, space)
    if folder is not None:
        try:
            model = cache.load(folder, device) if cache else load_model(folder, device=device)
            return folder, model
        except NotFound:  # replaced between finding and reading it
            pass
    name = store.get_space(space).name
    raise Conflict(
        f"space {name!r} has no in-situ model yet: remember objects, then train it "
        f"(`insitu learn {name}`, or POST /spaces/{name}/learn)"
    )


def model_status(store: Store, space: str) -> dict[str, Any]:
    """The model's header as a dict: ``trained`` false when there is none; else when and on
    which versions it was trained, its encoder, last epoch and accuracy, and its classes."""
    name = store.get_space(space).name
    folder = model_folder_found(store, name)
    try:
        header = json.loads((folder / "labels.json").read_text()) if folder else None
    except (OSError, json.JSONDecodeError):
        header = None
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


# -- training -----------------------------------------------------------------------------------


def training_versions(store: Store, space: str, versions: Iterable[str] | None = None) -> list[str]:
    """The versions a model would learn from: of ``versions`` (default all), those with a
    remembered object or a forgotten one. Fast (the stored records, no scene is opened).

    Raises:
        NotFound: unknown space or version.
        Conflict: no object is remembered, renamed or merged on them.
    """
    name = store.get_space(space).name
    chosen = (
        [store.get_version(name, v) for v in dict.fromkeys(versions)]
        if versions
        else store.list_versions(name)
    )
    out, tracked = [], False
    for v in chosen:
        labels = store.list_labels(name, v.name)
        objects = apply_labels(store.list_objects(name, v.name), labels).values()
        remembered = any(o["remembered"] and o["merged_into"] is None for o in objects)
        forgot = any(lab.action == "forget" for lab in labels)
        tracked |= remembered
        if remembered or forgot:
            out.append(v.name)
    if not tracked:
        where = f" on {', '.join(v.name for v in chosen)}" if versions else ""
        raise Conflict(NOTHING_TO_LEARN.format(space=name, where=where))
    return out


def learn_space(
    store: Store,
    space: str,
    versions: Iterable[str] | None = None,
    *,
    fresh: bool = False,
    config: TrainConfig | None = None,
    on_progress: ProgressFn | None = None,
    scene_of: SceneFn = _open,
    write_lock: LockFn = _no_lock,
    cache: ModelCache | None = None,
) -> TrainResult:
    """Train (or fine-tune) the space's in-situ model on what the user taught on ``versions``
    (default: every version with remembered objects) and install it atomically.

    The previous model is fine-tuned unless ``fresh`` or it was made with another encoder
    (then a new one is trained). The model's meta records the space, ``trained_at`` (UTC)
    and ``fine_tuned``.

    Args:
        on_progress: ``(fraction, stage)``: replay, then training's epochs, then save.
        scene_of / write_lock / cache: the server's scene cache, space lock and model cache.

    Raises:
        NotFound: unknown space or version; the space was deleted while training.
        Conflict: nothing is remembered on those versions.
    """
    report = on_progress or (lambda fraction, stage: None)
    sp = store.get_space(space)
    names = training_versions(store, sp.name, versions)
    cfg = config or TrainConfig()

    def logs() -> Iterator[tuple[str, Scene, list[Label]]]:
        for i, name in enumerate(names):
            v = store.get_version(sp.name, name)
            yield v.name, scene_of(v), store.list_labels(sp.name, v.name)
            report(0.05 * (i + 1) / len(names), "replay")

    report(0.0, "replay")
    sources = training_sources(logs())
    if not any(s.personalization.tracked for s in sources):
        raise Conflict(NOTHING_TO_LEARN.format(space=sp.name, where=""))
    init = None
    found = None if fresh else model_folder_found(store, sp.name)
    if found is not None:
        init = cache.load(found, cfg.device) if cache else load_model(found, device=cfg.device)
        try:
            for src in sources:
                init.check_scene(src.scene)
        except ConfigError:
            init = None  # another encoder now: start afresh

    def progress(fraction: float, stage: str) -> None:
        report(
            0.95 if stage == "done" else 0.05 + 0.9 * fraction, "save" if stage == "done" else stage
        )

    result = train_model(sources, init=init, config=cfg, on_progress=progress)
    result.model.meta = {
        **result.model.meta,
        "space": sp.name,
        "trained_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "fine_tuned": init is not None,
    }
    report(0.96, "save")
    with write_lock(sp.name):
        now = store.get_space(sp.name)  # NotFound if it was deleted meanwhile
        if now.created != sp.created:
            raise NotFound(f"space {sp.name!r} was deleted while training")
        install_model(result.model, now.path / MODEL_DIR)
    return result


def training_summary(result: TrainResult) -> dict[str, Any]:
    """What a training job reports: epochs, accuracy, loss, seconds, stop reason, classes,
    versions, fine_tuned, trained_at and the remembered objects' names."""
    model = result.model
    return {
        **result.to_dict(),
        "versions": list(model.meta.get("versions", [])),
        "fine_tuned": model.meta.get("fine_tuned"),
        "trained_at": model.meta.get("trained_at"),
        "positives": [e.display for e in model.labels.positives],
    }


# -- diff ---------------------------------------------------------------------------------------


@dataclass
class DiffRun:
    """A diff with what it was computed from (the scenes with their merges replayed)."""

    base: Version
    version: Version
    old: Scene
    new: Scene
    diff: Diff
    model_meta: dict

    def to_dict(self) -> dict[str, Any]:
        meta = self.model_meta
        return {
            "space": self.base.space,
            "base": self.base.name,
            "version": self.version.name,
            "model": {"trained_at": meta.get("trained_at"), "versions": meta.get("versions", [])},
            **self.diff.to_dict(),
        }


class DiffCache:
    """A few diffs, by versions, their active labels and the model's files."""

    def __init__(self, size: int = 8) -> None:
        self.size = size
        self._runs: OrderedDict[tuple, DiffRun] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple) -> DiffRun | None:
        with self._lock:
            run = self._runs.get(key)
            if run is not None:
                self._runs.move_to_end(key)
            return run

    def put(self, key: tuple, run: DiffRun) -> None:
        with self._lock:
            self._runs[key] = run
            while len(self._runs) > self.size:
                self._runs.popitem(last=False)


def previous_version(store: Store, v: Version) -> Version:
    """The version before ``v``.

    Raises:
        Conflict: ``v`` is the space's first version.
    """
    earlier = [x for x in store.list_versions(v.space) if x.index < v.index]
    if not earlier:
        raise Conflict(f"{v.space}/{v.name} is the first version: there is no base to diff with")
    return earlier[-1]


def diff_space(
    store: Store,
    space: str,
    base: str,
    version: str = "latest",
    *,
    device: str | None = None,
    scene_of: SceneFn = _open,
    models: ModelCache | None = None,
    cache: DiffCache | None = None,
) -> DiffRun:
    """The diff of ``version`` against ``base`` with the space's model: every object
    remembered on ``base`` unchanged, moved or missing, and the new objects.

    Raises:
        NotFound: unknown space or version.
        ConfigError: base and version are the same version.
        Conflict: no model yet.
    """
    b = store.get_version(space, base)
    v = store.get_version(b.space, version)
    if b.name == v.name:
        raise ConfigError(f"base and version are both {v.name}: diff two different versions")
    folder, model = space_model(store, b.space, device=device, cache=models)
    b_labels = store.list_labels(b.space, b.name)
    v_labels = store.list_labels(v.space, v.name)
    key = (
        str(b.path),
        b.created.isoformat(),
        v.name,
        v.created.isoformat(),
        model_stamp(folder),
        tuple(lab.id for lab in b_labels),
        tuple(lab.id for lab in v_labels),
    )
    run = cache.get(key) if cache else None
    if run is None:
        old, pers = replay_applicable(scene_of(b), b_labels)
        new, _ = replay_applicable(scene_of(v), v_labels)
        run = DiffRun(b, v, old, new, diff_versions(old, new, model, pers), dict(model.meta))
        if cache:
            cache.put(key, run)
    return run


def carry_over(store: Store, run: DiffRun, *, scene_of: SceneFn = _open) -> list[Label]:
    """Log on the run's later version what the user taught on its base, for every remembered
    object the diff found: fragments merged, the object remembered under its label, its
    personal name (:meth:`insitu.learn.diff.Diff.carry_forward`; each payload says
    ``carried_from``). Objects the user already taught on the later version keep what the
    user did; running it again adds nothing. Returns the labels added. The caller serialises
    writes to the space."""
    v = run.version
    _, taught = replay_applicable(scene_of(v), store.list_labels(v.space, v.name))
    added = []
    for action in run.diff.carry_forward(taught, base=run.base.name):
        payload = {k: val for k, val in action.items() if k != "action"}
        added.append(store.add_label(v.space, v.name, action["action"], payload))
    return added


def missing_mesh(run: DiffRun) -> tuple[Mesh, list[str]]:
    """The last geometry (base scene, in the later version's frame) of the remembered objects
    missing from it, as one red mesh, and their keys.

    Raises:
        NotFound: no remembered object is missing (or none has faces).
    """
    missing = [o.key for o in run.diff.by_state("missing")]
    if not missing:
        raise NotFound(
            f"no object remembered on {run.base.space}/{run.base.name} is missing from "
            f"{run.version.name}"
        )
    view = diff_colors(run.diff, run.old, run.new)
    parts = [m for m in view.missing if len(m["faces"])]
    if not parts:
        raise NotFound(
            f"the objects missing from {run.version.name} ({', '.join(missing)}) have no faces "
            f"in the mesh of {run.base.name} (too small to mesh)"
        )
    return _joined([(m["vertices"], m["faces"], m["color"]) for m in parts]), missing


def diff_mesh(run: DiffRun) -> Mesh:
    """The later version's mesh in the diff's colours (:data:`insitu.learn.diff.COLORS`),
    with the missing objects' last geometry in red."""
    view = diff_colors(run.diff, run.old, run.new)
    first = (run.new.mesh.vertices, run.new.mesh.faces, view.vertex_colors)
    rest = [(m["vertices"], m["faces"], COLORS["missing"]) for m in view.missing]
    return _joined([first, *rest])


def _joined(parts: list[tuple]) -> Mesh:
    """One mesh of (vertices, faces, colours) parts; a colour is per vertex or one RGB."""
    verts, faces, colors, offset = [], [], [], 0
    for v, f, c in parts:
        v = np.asarray(v, dtype=np.float32)
        c = np.asarray(c, dtype=np.uint8)
        verts.append(v)
        faces.append(np.asarray(f, dtype=np.int64) + offset)
        colors.append(c if c.ndim == 2 else np.tile(c, (len(v), 1)))
        offset += len(v)
    return Mesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(colors))
