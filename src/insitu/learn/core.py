"""The in-situ model of a space: network, label table, node attributes, open-set rule, memory."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from insitu.errors import ConfigError, NotFound
from insitu.learn.model import GraphClassifier

NULL_LABEL = "__null__"
"""Label of class 0: every object the user did not personalise."""


@dataclass(frozen=True)
class NodeSpec:
    """What a graph node carries: the voxel's fused feature, and optionally its geometry.

    The attribute vector is ``[feature (D), colour (3, RGB / 255 - 0.5), normal (3, unit),
    offset (3, metres from the object's centroid)]``, the optional parts only when enabled.
    Normal and offset are the geometric parts: training rotates both by the same random
    rotation (an object keeps its shape, not its pose), and with an offset the first
    EdgeConv's graph is the voxels' 3D neighbourhood (DGCNN's first layer on point clouds).
    """

    feature_dim: int
    """D, the encoder's feature width."""
    use_color: bool = False
    """Append the voxel's colour."""
    use_offset: bool = False
    """Append the voxel's offset to its object's centroid (randomly rotated in training)."""
    use_normal: bool = False
    """Append the voxel's surface normal (rotated with the offset in training)."""

    @property
    def in_dim(self) -> int:
        return self.feature_dim + 3 * (self.use_color + self.use_normal + self.use_offset)

    @property
    def geometry_slice(self) -> slice:
        """The columns that training rotates: normal and offset (empty when neither)."""
        return slice(self.in_dim - 3 * (self.use_normal + self.use_offset), self.in_dim)

    @property
    def offset_slice(self) -> slice | None:
        """The offset's columns (the node positions), or None."""
        return slice(self.in_dim - 3, self.in_dim) if self.use_offset else None

    def to_dict(self) -> dict:
        return {
            "feature_dim": self.feature_dim,
            "use_color": self.use_color,
            "use_offset": self.use_offset,
            "use_normal": self.use_normal,
        }

    @staticmethod
    def from_dict(d: dict) -> NodeSpec:
        return NodeSpec(
            int(d["feature_dim"]),
            bool(d["use_color"]),
            bool(d["use_offset"]),
            bool(d.get("use_normal", False)),  # models saved before normals were a part
        )


@dataclass
class ClassEntry:
    """One output class of the model.

    Attributes:
        index: output index (0 = null).
        label: identity (stable across versions; the key where it was first remembered).
        name: personal name, if any.
        key: the object's key in the version it was last trained from.
        class_name: the object's semantic class.
        version: that version's name, when known.
        active: False once forgotten (its output is masked, its index never reused).
    """

    index: int
    label: str
    name: str | None = None
    key: str | None = None
    class_name: str | None = None
    version: str | None = None
    active: bool = True

    @property
    def display(self) -> str:
        return self.name or self.key or self.label

    def to_dict(self) -> dict:
        return {
            "index": self.index,
            "label": self.label,
            "name": self.name,
            "key": self.key,
            "class_name": self.class_name,
            "version": self.version,
            "active": self.active,
        }

    @staticmethod
    def from_dict(d: dict) -> ClassEntry:
        return ClassEntry(
            int(d["index"]),
            str(d["label"]),
            d.get("name"),
            d.get("key"),
            d.get("class_name"),
            d.get("version"),
            bool(d.get("active", True)),
        )


@dataclass
class LabelTable:
    """Output classes in index order; entry 0 is the null class."""

    entries: list[ClassEntry] = field(default_factory=lambda: [ClassEntry(0, NULL_LABEL)])

    def __len__(self) -> int:
        return len(self.entries)

    def index_of(self, label: str) -> int:
        for e in self.entries:
            if e.label == label:
                return e.index
        raise NotFound(f"no class with label {label!r}")

    def get(self, label: str) -> ClassEntry | None:
        return next((e for e in self.entries if e.label == label), None)

    def add(self, label: str, **info) -> ClassEntry:
        """The entry of ``label``, created (next index) if new; ``info`` updates its fields."""
        if label == NULL_LABEL:
            raise ConfigError(f"{NULL_LABEL!r} is reserved for the null class")
        e = self.get(label)
        if e is None:
            e = ClassEntry(len(self.entries), label)
            self.entries.append(e)
        for k, v in info.items():
            setattr(e, k, v)
        return e

    def active_mask(self, device=None) -> torch.Tensor:
        """(C,) bool: classes the model may predict (null and every active class)."""
        return torch.tensor([e.active for e in self.entries], dtype=torch.bool, device=device)

    @property
    def positives(self) -> list[ClassEntry]:
        return [e for e in self.entries[1:] if e.active]

    def to_list(self) -> list[dict]:
        return [e.to_dict() for e in self.entries]

    @staticmethod
    def from_list(items: list[dict]) -> LabelTable:
        entries = [ClassEntry.from_dict(d) for d in items]
        if not entries or entries[0].label != NULL_LABEL:
            raise ConfigError("label table: entry 0 must be the null class")
        if [e.index for e in entries] != list(range(len(entries))):
            raise ConfigError("label table: indices must be 0..C-1 in order")
        return LabelTable(entries)


@dataclass
class InsituModel:
    """A trained in-situ model: what :func:`~insitu.learn.train.train_model` returns and
    :func:`~insitu.learn.persist.save_model` writes.

    Attributes:
        net: the graph classifier (on ``device``).
        labels: its output classes.
        nodes: what a node carries.
        n_points: voxels per graph (the paper: 30).
        openset: the calibrated open-set rule (see :mod:`insitu.learn.reid`), or None.
        memory: a bounded sample of training node attributes per class (``GraphPool``
            arrays) so later versions can fine-tune without the old scenes.
        meta: encoder name, voxel size, training summary.
    """

    net: GraphClassifier
    labels: LabelTable
    nodes: NodeSpec
    n_points: int = 30
    openset: dict | None = None
    memory: dict | None = None
    meta: dict = field(default_factory=dict)

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    def to(self, device) -> InsituModel:
        self.net.to(device)
        return self

    def check_scene(self, scene) -> None:
        """Raise ConfigError when a scene's features are not the space the model knows."""
        if scene.feature_dim != self.nodes.feature_dim:
            raise ConfigError(
                f"scene features are {scene.feature_dim}-d, the model expects "
                f"{self.nodes.feature_dim}-d"
            )
        enc = self.meta.get("encoder")
        if enc and scene.encoder_name != enc:
            raise ConfigError(
                f"scene was encoded with {scene.encoder_name!r}, the model with {enc!r}"
            )
