"""Saving and loading a space's in-situ model. No pickle.

A model folder holds:

- ``model.pt``: the network's ``state_dict`` (``torch.save``; read back with
  ``torch.load(weights_only=True)``, which refuses anything but tensors and plain types);
- ``labels.json``: format tag, architecture (:class:`ModelConfig`), node attributes, the
  label table, the open-set rule's scalars and the training summary;
- ``memory.npz``: the open-set bank and the graph memory (``np.load(allow_pickle=False)``).

Files are written under temporary names and renamed into place, ``labels.json`` last, so a
folder with a ``labels.json`` is complete. A space keeps its model in ``<space>/.model/``
(:data:`MODEL_DIR`), replaced as a whole by :func:`install_model`.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
import torch

from insitu.device import resolve_device
from insitu.errors import InsituError, NotFound
from insitu.learn.core import InsituModel, LabelTable, NodeSpec
from insitu.learn.model import GraphClassifier, ModelConfig

FORMAT = "insitu-learn-model"
FORMAT_VERSION = 1
_BANK = ("bank", "bank_class", "bank_tag", "center", "scale")
_MEMORY = ("attrs", "counts", "classes", "tags")

MODEL_DIR = ".model"
"""A space's model folder, inside the space's folder (the CLI and the server use it)."""


class ModelFileError(InsituError):
    """A model folder is missing a file, or its files do not fit together."""


def save_model(model: InsituModel, folder: str | Path) -> Path:
    """Write ``model`` into ``folder`` (created); return the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in model.net.state_dict().items()}
    _atomic(folder / "model.pt", lambda p: torch.save(state, p))
    arrays = {}
    rule = dict(model.openset or {})
    for k in _BANK:
        if k in rule:
            arrays[f"openset_{k}"] = np.asarray(rule.pop(k))
    for k, v in (model.memory or {}).items():
        arrays[f"memory_{k}"] = np.asarray(v)
    _atomic(folder / "memory.npz", lambda p: np.savez(p, **arrays))
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_config": model.net.config.to_dict(),
        "nodes": model.nodes.to_dict(),
        "n_points": model.n_points,
        "labels": model.labels.to_list(),
        "openset": rule or None,
        "meta": model.meta,
    }
    _atomic(folder / "labels.json", lambda f: f.write(json.dumps(header, indent=1).encode()))
    return folder


def install_model(model: InsituModel, folder: str | Path) -> Path:
    """Write ``model`` next to ``folder`` and swap it into place; return ``folder``.

    The model is saved into ``<folder>.tmp-<id>``; the current folder (if any) is renamed to
    ``<folder>.old-<id>``, the new one renamed into place, then the old one is removed, so a
    reader sees either the old model or the new one (a crash between the two renames leaves
    the old one as ``<folder>.old-<id>``). Leftovers ``<folder>.*-*`` of earlier crashes are
    removed. One writer of a folder at a time (the server holds the space's write lock).
    """
    folder = Path(folder)
    tag = uuid.uuid4().hex[:12]
    tmp = folder.with_name(f"{folder.name}.tmp-{tag}")
    old = folder.with_name(f"{folder.name}.old-{tag}")
    try:
        save_model(model, tmp)
        if folder.exists():
            os.replace(folder, old)
        os.replace(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    shutil.rmtree(old, ignore_errors=True)
    for debris in folder.parent.glob(f"{glob.escape(folder.name)}.*-*"):  # of earlier crashes
        shutil.rmtree(debris, ignore_errors=True)
    return folder


def _atomic(path: Path, write) -> None:
    """``write(file)`` into a temporary file beside ``path``, then rename it into place."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_model(folder: str | Path, *, device=None) -> InsituModel:
    """Read a model written by :func:`save_model` (onto ``device``: auto by default).

    Raises:
        NotFound: no model in ``folder``.
        ModelFileError: a file is unreadable or the files do not match each other.
    """
    folder = Path(folder)
    hpath = folder / "labels.json"
    if not hpath.is_file():
        raise NotFound(f"{folder}: no in-situ model here (labels.json is missing)")
    try:
        header = json.loads(hpath.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{hpath}: unreadable ({exc})") from None
    if header.get("format") != FORMAT:
        raise ModelFileError(f"{hpath}: not an insitu model (format {header.get('format')!r})")
    if header.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{hpath}: format version {header.get('format_version')}, this insitu reads "
            f"{FORMAT_VERSION}"
        )
    try:
        cfg = ModelConfig.from_dict(header["model_config"])
        nodes = NodeSpec.from_dict(header["nodes"])
        labels = LabelTable.from_list(header["labels"])
    except (KeyError, TypeError, ValueError, InsituError) as exc:
        raise ModelFileError(f"{hpath}: invalid header ({exc})") from None
    if cfg.in_dim != nodes.in_dim:
        raise ModelFileError(
            f"{hpath}: the network takes {cfg.in_dim}-d nodes, the node spec gives {nodes.in_dim}"
        )
    if cfg.n_classes != len(labels):
        raise ModelFileError(
            f"{hpath}: the network has {cfg.n_classes} outputs, the label table "
            f"{len(labels)} classes"
        )
    state = _load_state(folder / "model.pt")
    net = GraphClassifier(cfg)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise ModelFileError(
            f"{folder / 'model.pt'}: weights do not match labels.json ({first})"
        ) from None
    openset, memory = _load_arrays(folder / "memory.npz", header.get("openset"))
    model = InsituModel(
        net.to(resolve_device(device)).eval(),
        labels,
        nodes,
        n_points=int(header.get("n_points", 30)),
        openset=openset,
        memory=memory,
        meta=header.get("meta", {}),
    )
    return model


def _load_state(path: Path) -> dict:
    if not path.is_file():
        raise ModelFileError(f"{path}: file is missing")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for bad or unsafe files
        raise ModelFileError(f"{path}: not a weights-only state_dict ({exc})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ModelFileError(f"{path}: not a state_dict of tensors")
    return state


def _load_arrays(path: Path, rule: dict | None):
    if not path.is_file():
        raise ModelFileError(f"{path}: file is missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ModelFileError(f"{path}: unreadable ({exc})") from None
    openset = None
    if rule is not None:
        missing = [k for k in _BANK if f"openset_{k}" not in arrays]
        if missing:
            raise ModelFileError(f"{path}: open-set bank arrays missing: {missing}")
        openset = {**rule, **{k: arrays[f"openset_{k}"] for k in _BANK}}
        if not len(openset["bank"]) == len(openset["bank_class"]) == len(openset["bank_tag"]):
            raise ModelFileError(f"{path}: open-set bank arrays differ in length")
    memory = None
    if any(k.startswith("memory_") for k in arrays):
        missing = [k for k in _MEMORY if f"memory_{k}" not in arrays]
        if missing:
            raise ModelFileError(f"{path}: memory arrays missing: {missing}")
        memory = {k: arrays[f"memory_{k}"] for k in _MEMORY}
    return openset, memory
