"""Re-identification: classify the objects of a new version, with an open-set rule.

Each object is classified from ``n_graphs`` random graphs of its voxels (their softmax and
embeddings averaged). It is *known* when its embedding lies within ``tau`` of a training
object's draws, else unknown (new): the softmax alone spreads its mass over the classes it
knows, whatever the input. ``tau`` is read off the training data (:func:`calibrate`);
docs/diff.md ("Open-set rule") gives the rule and its reasons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from insitu.errors import ConfigError
from insitu.learn.core import InsituModel
from insitu.learn.data import GraphPool, GraphSampler, node_attributes, object_members
from insitu.scene.scene import Scene

N_GRAPHS = 16
"""Graphs drawn per object at inference (their probabilities and embeddings averaged)."""
IN_QUANTILE = 0.99
"""Quantile of the resampling distances taken as the in-distribution distance."""


@torch.no_grad()
def object_outputs(
    model: InsituModel,
    pool: GraphPool,
    *,
    n_graphs: int = N_GRAPHS,
    rounds: int = 1,
    seed: int = 0,
    batch: int = 512,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean probabilities (G, R, C) and mean embeddings (G, R, E) of each group, from
    ``rounds`` independent object-level draws of ``n_graphs`` graphs each (on CPU)."""
    net = model.net.eval()
    dev = model.device
    sampler = GraphSampler(pool, model.nodes, n_points=model.n_points, device=dev, seed=seed)
    mask = model.labels.active_mask(dev)
    gid = torch.arange(len(pool)).repeat_interleave(rounds * n_graphs)
    probs, embs = [], []
    for s in range(0, len(gid), batch):
        e = net.embed(sampler.draw(gid[s : s + batch]))
        logits = net.classify(e).masked_fill(~mask, float("-inf"))
        probs.append(torch.softmax(logits, dim=1).cpu())
        embs.append(e.cpu())
    G = len(pool)
    P = torch.cat(probs).reshape(G, rounds, n_graphs, -1).mean(2)
    E = torch.cat(embs).reshape(G, rounds, n_graphs, -1).mean(2)
    return P, E


def standardize(E: torch.Tensor, center: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Unit vectors of ``(E - center) / scale`` (per dimension, from the training bank).

    Raw embeddings share a large common component (the last hidden layer is a LeakyReLU of
    a BatchNorm), which makes plain cosine distances tiny and compressed; standardising by
    the bank's per-dimension mean and spread first spreads them (a diagonal Mahalanobis)."""
    return torch.nn.functional.normalize((E - center) / scale, dim=-1)


def _cosine_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (1.0 - a @ b.T).clamp(min=0.0)


def calibrate(model: InsituModel, pool: GraphPool, *, rounds: int = 8, seed: int = 0) -> dict:
    """The open-set rule of a trained model, from its training pool (docs/diff.md).

    Returns a dict: scalars ``threshold``, ``d_in``, ``d_between``, and arrays ``center``,
    ``scale`` (E,) (the standardisation) and the bank: ``bank`` (M, E) standardised unit
    embeddings, ``bank_class`` (M,), ``bank_tag`` (M,).
    """
    if rounds < 2:
        raise ConfigError("calibrate: rounds must be >= 2 (half bank, half queries)")
    _, E = object_outputs(model, pool, rounds=rounds, seed=seed + 101)
    flat = E.reshape(-1, E.shape[2])
    center, scale = flat.mean(0), flat.std(0).clamp(min=1e-6)
    E = standardize(E, center, scale)
    G, R, _ = E.shape
    half = R // 2
    bank, queries = E[:, :half].reshape(G * half, -1), E[:, half:].reshape(-1, E.shape[2])
    d_in = _cosine_distance(queries, bank).min(1).values
    big = torch.from_numpy(pool.counts >= model.n_points // 2)  # fragments resample poorly
    q_groups = big.repeat_interleave(R - half)
    d_in_q = float(torch.quantile(d_in[q_groups] if q_groups.any() else d_in, IN_QUANTILE))
    classes = torch.from_numpy(pool.classes)
    d_between = _between(E, classes, big)
    if d_between is None:
        d_between = 100.0 * max(d_in_q, 1e-6)
    threshold = math.sqrt(max(d_in_q, 1e-6) * max(d_between, 1e-6))
    return {
        "rule": "knn-cosine",
        "threshold": threshold,
        "d_in": d_in_q,
        "d_between": d_between,
        "n_graphs": N_GRAPHS,
        "center": center.numpy().astype(np.float32),
        "scale": scale.numpy().astype(np.float32),
        "bank": E.reshape(G * R, -1).numpy().astype(np.float32),
        "bank_class": classes.repeat_interleave(R).numpy(),
        "bank_tag": np.array([t for t in pool.tags for _ in range(R)], dtype=np.str_),
    }


def _between(E: torch.Tensor, classes: torch.Tensor, big: torch.Tensor) -> float | None:
    """Smallest distance between draws of two different positive classes (or, with one
    positive class, between it and the large null objects)."""
    pos = torch.unique(classes[classes > 0])
    best = None
    for c in pos.tolist():
        mine = E[classes == c].reshape(-1, E.shape[2])
        others = (classes > 0) & (classes != c) if len(pos) > 1 else (classes == 0) & big
        if not others.any():
            continue
        d = float(_cosine_distance(mine, E[others].reshape(-1, E.shape[2])).min())
        best = d if best is None else min(best, d)
    return best


@dataclass(frozen=True)
class Identification:
    """What the model says about one object of a scene.

    Attributes:
        key: the object's key in the classified scene.
        index: predicted class (0 = null: a known, non-personalised object), -1 if unknown.
        label: the predicted class's label (None for null or unknown).
        probability: averaged softmax probability of ``index`` (of ``softmax_index`` when
            unknown).
        softmax_index: argmax of the averaged softmax.
        distance: open-set score: cosine distance to the nearest training draw.
        threshold: the model's open-set threshold (known iff distance <= threshold).
        nearest: the training object of that nearest draw (``"<version>/<key>"``).
        nearest_index: that training object's class (set even when unknown).
    """

    key: str
    index: int
    label: str | None
    probability: float
    softmax_index: int
    distance: float
    threshold: float
    nearest: str
    nearest_index: int

    @property
    def known(self) -> bool:
        return self.index >= 0

    @property
    def tracked(self) -> bool:
        return self.index > 0

    def to_dict(self) -> dict:
        return {
            "key": self.key,
            "index": self.index,
            "label": self.label,
            "known": self.known,
            "probability": round(self.probability, 4),
            "softmax_index": self.softmax_index,
            "distance": round(self.distance, 6),
            "threshold": round(self.threshold, 6),
            "nearest": self.nearest,
            "nearest_index": self.nearest_index,
        }


def identify(
    model: InsituModel,
    scene: Scene,
    *,
    keys: list[str] | None = None,
    n_graphs: int = N_GRAPHS,
    seed: int = 0,
    threshold_scale: float = 1.0,
) -> list[Identification]:
    """Classify objects of ``scene`` (all, or ``keys``) with the open-set rule.

    ``threshold_scale`` multiplies the calibrated threshold (> 1: more objects known).

    Raises:
        ConfigError: the model has no open-set calibration, or the scene's features are of
            another encoder or width.
    """
    ids, _ = identify_with_distances(
        model, scene, keys=keys, n_graphs=n_graphs, seed=seed, threshold_scale=threshold_scale
    )
    return ids


def identify_with_distances(
    model: InsituModel,
    scene: Scene,
    *,
    keys: list[str] | None = None,
    n_graphs: int = N_GRAPHS,
    seed: int = 0,
    threshold_scale: float = 1.0,
) -> tuple[list[Identification], np.ndarray]:
    """:func:`identify`, and (n, C) the distance of each object to each class: to the
    class's nearest training draw (inf for classes without one, or inactive)."""
    model.check_scene(scene)
    rule = model.openset
    if not rule:
        raise ConfigError("the model has no open-set calibration (train it first)")
    if threshold_scale <= 0:
        raise ConfigError(f"threshold_scale must be > 0, got {threshold_scale}")
    objs = scene.objects if keys is None else [scene.object(k) for k in keys]
    n_classes = len(model.labels)
    if not objs:
        return [], np.zeros((0, n_classes))
    members = object_members(scene)
    pool = GraphPool.build(
        [(node_attributes(scene, members[o.object_id], model.nodes), 0, o.key) for o in objs]
    )
    P, E = object_outputs(model, pool, n_graphs=n_graphs, seed=seed)
    center = torch.as_tensor(np.asarray(rule["center"]), dtype=torch.float32)
    scale = torch.as_tensor(np.asarray(rule["scale"]), dtype=torch.float32)
    P, E = P[:, 0], standardize(E[:, 0], center, scale)
    bank = torch.as_tensor(np.asarray(rule["bank"]), dtype=torch.float32)
    bank_class = np.asarray(rule["bank_class"])
    bank_tag = [str(t) for t in rule["bank_tag"]]
    active = model.labels.active_mask().numpy()
    usable = torch.from_numpy(active[bank_class])
    d = _cosine_distance(E, bank)
    d[:, ~usable] = float("inf")
    per_class = np.full((len(objs), n_classes), np.inf)
    dn = d.numpy()
    for c in np.unique(bank_class):
        if active[c]:
            per_class[:, c] = dn[:, bank_class == c].min(1)
    dist, near = d.min(1)
    tau = float(rule["threshold"]) * threshold_scale
    bank_class_t = torch.from_numpy(bank_class)
    out = []
    for i, o in enumerate(objs):
        j = int(near[i])
        sm = int(P[i].argmax())
        idx = -1
        if dist[i] <= tau:
            # The averaged softmax picks the class, among those the open-set rule allows.
            ok_sm = bool((d[i][bank_class_t == sm] <= tau).any())
            idx = sm if ok_sm else int(bank_class[j])
        out.append(
            Identification(
                key=o.key,
                index=idx,
                label=model.labels.entries[idx].label if idx > 0 else None,
                probability=float(P[i, idx]) if idx >= 0 else float(P[i].max()),
                softmax_index=sm,
                distance=float(dist[i]),
                threshold=tau,
                nearest=bank_tag[j],
                nearest_index=int(bank_class[j]),
            )
        )
    return out, per_class


def between_object_distance(model: InsituModel) -> float:
    """The median distance between the training draws of a personalised object and those
    of another training object (personalised or null): how far apart the model puts two
    different objects of the training scan (the ``model`` cue's scale in
    :mod:`insitu.learn.evidence`)."""
    rule = model.openset or {}
    if "bank" not in rule:
        raise ConfigError("the model has no open-set calibration (train it first)")
    bank = torch.as_tensor(np.asarray(rule["bank"]), dtype=torch.float32)
    classes = np.asarray(rule["bank_class"])
    tags = np.asarray([str(t) for t in rule["bank_tag"]])
    d = _cosine_distance(bank, bank).numpy()
    uniq, tag_id = np.unique(tags, return_inverse=True)
    values = []
    for t in range(len(uniq)):
        rows = tag_id == t
        if classes[rows][0] <= 0:
            continue
        # nearest draw of each other object: min over its draws, per object
        sub = d[rows]
        mins = np.full(len(uniq), np.inf)
        np.minimum.at(mins, tag_id, sub.min(0))
        mins[t] = np.inf
        values.extend(mins[np.isfinite(mins)].tolist())
    return float(np.median(values)) if values else float(rule.get("d_between", 1.0))
