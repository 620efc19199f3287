"""Training the in-situ model: random 30-voxel graphs per object, null class 0, early stop.

Each training graph is ``n_points`` voxels drawn at random from one object (a fresh draw
every time: the augmentation); its class is the object's label index, or 0 (null) for an
object the user did not personalise. Every epoch draws ``graphs_per_class`` graphs per
class present (positive classes equally often; the null class gets ``null_fraction`` of the
graphs, or its equal share if that is larger). Training stops when an epoch's training
accuracy reaches ``target_accuracy`` and ``cooldown_epochs`` more epochs have run (the
paper: 95 %, 10), or at ``max_epochs``, or when ``time_budget_s`` has passed.

Incremental training: pass the previous :class:`InsituModel` as ``init``. Its label table
is extended (old indices never change), its output layer grows, and its weights are
fine-tuned; graphs of old classes come from the sources that still track them and from the
model's memory (a bounded sample of each class's node attributes saved with the model), so
the old scenes are not needed.

Determinism: with the same sources, config and seed, on the same device and thread count,
two trainings give identical weights, unless the time budget (wall clock) ends them.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from insitu.device import resolve_device
from insitu.errors import ConfigError, NotFound
from insitu.learn.actions import Personalization, replay_applicable
from insitu.learn.core import InsituModel, LabelTable, NodeSpec
from insitu.learn.data import GraphPool, GraphSampler, node_attributes, object_members
from insitu.learn.model import GraphClassifier, ModelConfig
from insitu.learn.reid import calibrate
from insitu.scene.scene import Scene

log = logging.getLogger(__name__)

ProgressFn = Callable[[float, str], None]
"""``on_progress(fraction in [0, 1], stage)``, as in :mod:`insitu.pipeline`."""


@dataclass(frozen=True)
class TrainConfig:
    """How the in-situ model is trained (the paper's values where it gives them)."""

    n_points: int = 30
    """Voxels per graph (the paper: 30)."""
    batch_size: int = 128
    """Graphs per optimiser step (the paper: 128)."""
    graphs_per_class: int = 64
    """Graphs per class present in one epoch (the paper does not say; with 32 the early
    stop comes before the embedding separates look-alike objects well)."""
    null_fraction: float = 0.25
    """Share of null-class graphs (at least the null class's equal share)."""
    max_epochs: int = 200
    """Upper bound on epochs (the paper: 200)."""
    lr: float = 1e-3
    """Adam learning rate (the paper: 1e-3)."""
    target_accuracy: float = 0.95
    """Epoch training accuracy that starts the cool-down (the paper: 95 %)."""
    cooldown_epochs: int = 10
    """Epochs trained after the target is reached (the paper: 10)."""
    time_budget_s: float | None = 120.0
    """Stop after this much wall-clock training time (None: no limit)."""
    seed: int = 0
    """Seeds the weights, the graph draws and dropout."""
    use_color: bool = True
    """Node attribute: append colour (only for a new model)."""
    use_normal: bool = True
    """Node attribute: append the surface normal (only for a new model)."""
    use_offset: bool = True
    """Node attribute: append the offset to the object's centroid, and build the first
    EdgeConv graph from these positions (only for a new model)."""
    max_rows_per_group: int = 4096
    """At most this many voxels of one object are kept to draw from (walls are large)."""
    memory_rows_per_group: int = 512
    """Voxels per group kept in the model's memory for later fine-tuning."""
    memory_groups_per_class: int = 4
    """Groups kept in memory per positive class (the newest)."""
    memory_null_groups: int = 64
    """Null-class groups kept in memory (the newest)."""
    calibration_rounds: int = 8
    """Object-level draws per training object for the open-set calibration."""
    device: str | None = None
    """"auto"/None (CUDA when present), "cpu", "cuda"."""
    progress: bool = True
    """Show a tqdm bar (epoch, loss, accuracy)."""

    def __post_init__(self) -> None:
        if self.n_points < 2 or self.batch_size < 2 or self.graphs_per_class < 1:
            raise ConfigError("TrainConfig: n_points, batch_size >= 2 and graphs_per_class >= 1")
        if not 0 < self.null_fraction < 1 or not 0 < self.target_accuracy <= 1:
            raise ConfigError("TrainConfig: null_fraction in (0, 1), target_accuracy in (0, 1]")
        if self.max_epochs < 1 or self.cooldown_epochs < 0 or self.lr <= 0:
            raise ConfigError("TrainConfig: max_epochs >= 1, cooldown_epochs >= 0, lr > 0")


@dataclass(frozen=True)
class TrainingSource:
    """One version's scene and what the user taught on it (after :func:`replay`)."""

    scene: Scene
    personalization: Personalization
    version: str | None = None


@dataclass
class TrainResult:
    model: InsituModel
    epochs: int
    accuracy: float
    """Training accuracy of the last epoch."""
    loss: float
    seconds: float
    stopped: str
    """Why training ended: "accuracy" (target + cool-down), "epochs" or "time"."""
    history: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "epochs": self.epochs,
            "accuracy": round(self.accuracy, 4),
            "loss": round(self.loss, 5),
            "seconds": round(self.seconds, 3),
            "stopped": self.stopped,
            "classes": len(self.model.labels),
        }


def training_sources(
    logs: Iterable[tuple[str | None, Scene, Iterable[Any]]], *, tracked_only: bool = False
) -> list[TrainingSource]:
    """The training sources of versions, each given as ``(version, scene, action log)``: the
    scene with the log's applicable actions replayed (:func:`replay_applicable`), in order.
    A version that tracks no object counts for the labels it forgot (their classes are
    retired), or not at all with ``tracked_only``."""
    out = []
    for version, scene, actions in logs:
        sc, pers = replay_applicable(scene, actions)
        if pers.tracked or (pers.forgotten and not tracked_only):
            out.append(TrainingSource(sc, pers, version))
    return out


def build_pool(
    sources: Sequence[TrainingSource],
    labels: LabelTable,
    nodes: NodeSpec,
    *,
    max_rows: int,
    seed: int,
) -> GraphPool:
    """Groups of every object of every source: tracked ones under their label's index (added
    to ``labels`` when new), all others under 0 (null)."""
    rng = np.random.default_rng([seed, 7])
    groups = []
    for src in sources:
        sc, pers = src.scene, src.personalization
        known = {o.key for o in sc.objects}
        missing = [k for k in pers.tracked if k not in known]
        if missing:
            raise NotFound(f"tracked objects not in the scene: {missing}")
        members = object_members(sc)
        for o in sc.objects:
            rows = members[o.object_id]
            if len(rows) > max_rows:
                rows = np.sort(rng.choice(rows, max_rows, replace=False))
            t = pers.tracked.get(o.key)
            cls = 0
            if t is not None:
                cls = labels.add(
                    t.label, name=t.name, key=o.key, class_name=o.class_name,
                    version=src.version, active=True,
                ).index  # fmt: skip
            tag = f"{src.version}/{o.key}" if src.version else o.key
            groups.append((node_attributes(sc, rows, nodes), cls, tag))
    return GraphPool.build(groups)


def train_model(
    sources: Sequence[TrainingSource] | TrainingSource,
    *,
    init: InsituModel | None = None,
    config: TrainConfig | None = None,
    model_config: dict | None = None,
    on_progress: ProgressFn | None = None,
) -> TrainResult:
    """Train (or, with ``init``, fine-tune) the in-situ model of a space.

    Args:
        sources: the versions to learn from, each a scene with its personalisation.
        init: a previous model to extend and fine-tune (its weights are not modified).
        config: training options.
        model_config: :class:`ModelConfig` overrides for a new model (``emb_dim``, ``k``,
            ``edge_mode``, ...).
        on_progress: called with (fraction, stage) for server jobs.

    Raises:
        ConfigError: nothing tracked, features of another width or encoder than ``init``.
        NotFound: a tracked key is not in its scene.
    """
    cfg = config or TrainConfig()
    sources = [sources] if isinstance(sources, TrainingSource) else list(sources)
    if not sources:
        raise ConfigError("train_model: no sources")
    device = resolve_device(cfg.device)
    t_start = time.perf_counter()
    nodes, labels, pool = _prepare(sources, init, cfg)
    present = sorted(set(pool.classes.tolist()))
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(cfg.seed)
        if init is not None:
            net = copy.deepcopy(init.net).to(device)
            net.grow(len(labels), generator=torch.Generator().manual_seed(cfg.seed + 1))
        else:
            mc = ModelConfig(
                in_dim=nodes.in_dim,
                n_classes=len(labels),
                **{"spatial_graph": nodes.use_offset, **(model_config or {})},
            )
            net = GraphClassifier(mc).to(device)
        model = InsituModel(net, labels, nodes, n_points=cfg.n_points, meta={})
        result = _fit(
            model, pool, present, cfg, device=device, t_start=t_start, on_progress=on_progress
        )
    model.openset = calibrate(model, pool, rounds=cfg.calibration_rounds, seed=cfg.seed)
    model.memory = _memory(pool, cfg).to_arrays()
    model.meta = {
        "encoder": sources[0].scene.encoder_name,
        "voxel_size_m": sources[0].scene.voxel_size_m,
        "versions": [s.version for s in sources],
        "train": result.to_dict(),
        "train_config": {"seed": cfg.seed, "n_points": cfg.n_points, "lr": cfg.lr},
    }
    result.seconds = time.perf_counter() - t_start
    if on_progress is not None:
        on_progress(1.0, "done")
    return result


def _prepare(sources, init: InsituModel | None, cfg: TrainConfig):
    """Node spec, label table (extended) and the pool to draw from: the model's memory
    first, then the sources (newest last), without retired classes."""
    if init is not None:
        for s in sources:
            init.check_scene(s.scene)
        nodes, labels = init.nodes, copy.deepcopy(init.labels)
    else:
        nodes = NodeSpec(
            sources[0].scene.feature_dim, cfg.use_color, cfg.use_offset, cfg.use_normal
        )
        labels = LabelTable()
    encoders = {s.scene.encoder_name for s in sources}
    if len(encoders) > 1:
        raise ConfigError(f"sources come from different encoders: {sorted(encoders)}")
    pool = build_pool(sources, labels, nodes, max_rows=cfg.max_rows_per_group, seed=cfg.seed)
    if init is not None and init.memory is not None:
        pool = GraphPool.from_arrays(init.memory).merged(pool)
    forgotten = set().union(*(s.personalization.forgotten for s in sources))
    for e in labels.entries[1:]:
        if e.label in forgotten:
            e.active = False
    inactive = {e.index for e in labels.entries if not e.active}
    pool = GraphPool.build([g for g in pool.groups() if g[1] not in inactive])
    present = set(pool.classes.tolist())
    if not any(c > 0 for c in present):
        raise ConfigError("nothing to learn: no tracked (remembered) objects")
    untrained = [e.display for e in labels.positives if e.index not in present]
    if untrained:
        log.warning("no training data for %s (kept, not trained)", untrained)
    return nodes, labels, pool


def _memory(pool: GraphPool, cfg: TrainConfig) -> GraphPool:
    """The bounded sample of the pool kept with the model (newest groups per class)."""
    rng = np.random.default_rng([cfg.seed, 11])
    groups = pool.groups()
    pos = GraphPool.build([g for g in groups if g[1] > 0]).subsample(
        rng, per_group=cfg.memory_rows_per_group, max_groups_per_class=cfg.memory_groups_per_class
    )
    null = [g for g in groups if g[1] == 0][-cfg.memory_null_groups :]
    if not null:
        return pos
    return pos.merged(
        GraphPool.build(null).subsample(
            rng, per_group=cfg.memory_rows_per_group, max_groups_per_class=len(null)
        )
    )


class Adam:
    """Adam (Kingma and Ba, 2015) with ``torch.optim.Adam``'s defaults and arithmetic
    (betas 0.9 / 0.999, eps 1e-8 added after the bias-corrected square root; no weight decay,
    no AMSGrad), in plain tensor ops.

    Why not ``torch.optim.Adam``: its ``step`` imports ``torch._dynamo`` on a process's first
    call, 1.5-3 s on this project's 2-core CPU, which every ``insitu learn`` and server
    training paid before its first batch (a fifth to a third of a 10-object training). The
    same parameter trajectory as torch's (tested)."""

    def __init__(self, params: Iterable[torch.Tensor], *, lr: float = 1e-3) -> None:
        self.params = [q for q in params if q.requires_grad]
        self.lr, self.beta1, self.beta2, self.eps = lr, 0.9, 0.999, 1e-8
        self.m = [torch.zeros_like(q) for q in self.params]
        self.v = [torch.zeros_like(q) for q in self.params]
        self.t = [0] * len(self.params)  # steps per parameter, as torch counts them

    def zero_grad(self, set_to_none: bool = True) -> None:
        for q in self.params:
            if set_to_none:
                q.grad = None
            elif q.grad is not None:
                q.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        b1, b2 = self.beta1, self.beta2
        for i, (q, m, v) in enumerate(zip(self.params, self.m, self.v, strict=True)):
            if q.grad is None:  # no gradient, no step (its moments and count stay)
                continue
            self.t[i] += 1
            step_size = self.lr / (1 - b1 ** self.t[i])
            root_c2 = math.sqrt(1 - b2 ** self.t[i])
            g = q.grad
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            q.addcdiv_(m, (v.sqrt() / root_c2).add_(self.eps), value=-step_size)


def _class_table(pool: GraphPool, n_classes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(C, G_max) group ids of each class (padded) and (C,) their counts."""
    per = [np.flatnonzero(pool.classes == c) for c in range(n_classes)]
    width = max(1, max(len(p) for p in per))
    table = np.zeros((n_classes, width), dtype=np.int64)
    for c, p in enumerate(per):
        table[c, : len(p)] = p
    return torch.from_numpy(table), torch.tensor([len(p) for p in per])


def _fit(
    model: InsituModel,
    pool: GraphPool,
    present: Sequence[int],
    cfg: TrainConfig,
    *,
    device: torch.device,
    t_start: float,
    on_progress: ProgressFn | None,
) -> TrainResult:
    """Train ``model.net`` in place on graphs drawn from ``pool`` (classes ``present``) until
    the stop rule, the epoch limit or the time budget (counted from ``t_start``)."""
    net, labels = model.net, model.labels
    C = len(labels)
    sampler = GraphSampler(pool, model.nodes, n_points=cfg.n_points, device=device, seed=cfg.seed)
    table, counts = _class_table(pool, C)
    positives = [c for c in present if c > 0]
    p = torch.zeros(C, dtype=torch.float64)
    p_null = max(cfg.null_fraction, 1.0 / len(present)) if 0 in present else 0.0
    p[positives] = (1.0 - p_null) / len(positives)
    p[0] = p_null
    mask = labels.active_mask(device)
    n_batches = max(1, math.ceil(len(present) * cfg.graphs_per_class / cfg.batch_size))
    opt = Adam(net.parameters(), lr=cfg.lr)
    history: list[dict] = []
    cooldown: int | None = None
    stopped, acc, loss_v = "epochs", 0.0, float("nan")
    bar = tqdm(range(cfg.max_epochs), desc="learn", unit="epoch", disable=not cfg.progress)
    net.train()
    for epoch in bar:
        correct = total = 0
        loss_sum = 0.0
        for _ in range(n_batches):
            y = torch.multinomial(p, cfg.batch_size, replacement=True, generator=sampler.gen)
            u = torch.rand(cfg.batch_size, generator=sampler.gen, dtype=torch.float64)
            groups = table[y, (u * counts[y]).long()]
            x = sampler.draw(groups, augment=True)
            yd = y.to(device)
            logits = net(x).masked_fill(~mask, float("-inf"))
            loss = F.cross_entropy(logits, yd)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            loss_sum += float(loss.detach()) * len(y)
            correct += int((logits.detach().argmax(1) == yd).sum())
            total += len(y)
        acc, loss_v = correct / total, loss_sum / total
        elapsed = time.perf_counter() - t_start
        history.append({"epoch": epoch + 1, "loss": loss_v, "accuracy": acc, "seconds": elapsed})
        bar.set_postfix(loss=f"{loss_v:.3f}", acc=f"{acc:.3f}")
        if cooldown is None and acc >= cfg.target_accuracy:
            cooldown = cfg.cooldown_epochs
        elif cooldown is not None:
            cooldown -= 1
        if on_progress is not None:
            frac = (epoch + 1) / cfg.max_epochs
            if cooldown is not None:
                frac = max(frac, 1 - cooldown / max(1, cfg.cooldown_epochs + 1))
            if cfg.time_budget_s:
                frac = max(frac, elapsed / cfg.time_budget_s)
            on_progress(min(0.95, 0.95 * frac), "train")
        if cooldown is not None and cooldown <= 0:
            stopped = "accuracy"
            break
        if cfg.time_budget_s is not None and elapsed >= cfg.time_budget_s:
            stopped = "time"
            break
    bar.close()
    net.eval()
    return TrainResult(
        model, len(history), acc, loss_v, time.perf_counter() - t_start, stopped, history
    )
