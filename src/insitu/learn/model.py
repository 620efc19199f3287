"""The in-situ model: a DGCNN-style graph classifier (EdgeConv over k-NN graphs), plain PyTorch.

A graph is a small set of surface voxels of one object (30 in the paper) with one attribute
vector per node (the voxel's fused feature, optionally colour and offset to the object's
centroid). The network follows DGCNN (Wang et al. 2019): EdgeConv layers whose k-NN graph
is recomputed in each layer's input space (``cdist`` + ``topk``, no graph library), the
layers' outputs concatenated, lifted to an embedding, max- and mean-pooled over the nodes,
and an MLP head with dropout.

Three changes make it fast on a CPU; the first is a different (smaller) network, the other
two compute exactly the same function (``benchmarks/insitu_learning.py`` measures each):

- the node attributes are projected down (``proj_dim``) before the first EdgeConv, so a
  512-d CLIP feature costs one (N, 512) x (512, 64) product per graph, not one per edge;
- each EdgeConv's linear layer on the edge feature ``[x_i, x_j - x_i]`` is split into
  per-node parts, ``W [x_i, x_j - x_i] = (W_a - W_b) x_i + W_b x_j``, computed once per node
  *before* the neighbour gather (``edge_mode="split"``);
- BatchNorm + LeakyReLU are monotonic per channel, so the neighbour max is taken before
  them, with the batch statistics of all edges computed in closed form
  (``edge_mode="fused"``, the default): no autograd tensor of edge size at all.
  ``edge_mode="naive"`` is the textbook form, for comparison and tests.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from insitu.errors import ConfigError, ShapeError

EDGE_MODES = ("fused", "split", "naive")
"""EdgeConv implementations, fastest first (see :class:`EdgeConv`)."""


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of :class:`GraphClassifier` (saved with the weights)."""

    in_dim: int
    """Node attribute width: feature dim D (+3 with colour, +3 with centroid offset)."""
    n_classes: int
    """Output classes, null (index 0) included."""
    k: int = 20
    """Neighbours per node in each EdgeConv graph (the paper: 20; capped at the node count)."""
    proj_dim: int = 64
    """Per-node projection of the input attributes before the first EdgeConv (0: none)."""
    edge_dims: tuple[int, ...] = (64, 64)
    """Output width of each EdgeConv layer. DGCNN's classifier has (64, 64, 128, 256); on
    30-node graphs (k = 20: nearly complete) two layers re-identify as well and train about
    4x faster on a CPU (``benchmarks/insitu_learning.py`` compares them)."""
    emb_dim: int = 256
    """Embedding width before pooling (the paper: 1024; 256 re-identifies as well here)."""
    head_dims: tuple[int, ...] = (256, 128)
    """Hidden widths of the classification MLP (its last is the open-set embedding)."""
    dropout: float = 0.5
    """Dropout between head layers (the paper: 0.5)."""
    edge_mode: str = "fused"
    """EdgeConv implementation (see :class:`EdgeConv`): "fused", "split" or "naive"."""
    spatial_graph: bool = False
    """The last 3 input columns are node positions, and the first EdgeConv's k-NN graph is
    built from them (the object's 3D neighbourhood, as DGCNN's first layer on point
    clouds); later layers build theirs in their input space as always."""

    def __post_init__(self) -> None:
        if self.in_dim < 1 or self.n_classes < 1 or self.k < 1:
            raise ConfigError(
                f"ModelConfig: need in_dim, n_classes, k >= 1; got {self.in_dim}, "
                f"{self.n_classes}, {self.k}"
            )
        if not self.edge_dims or min(self.edge_dims) < 1 or self.emb_dim < 1:
            raise ConfigError("ModelConfig: edge_dims and emb_dim must be positive")
        if not self.head_dims or min(self.head_dims) < 1:
            raise ConfigError("ModelConfig: head_dims must be positive")
        if self.edge_mode not in EDGE_MODES:
            raise ConfigError(f"ModelConfig: edge_mode must be one of {EDGE_MODES}")
        if self.spatial_graph and self.in_dim < 3:
            raise ConfigError("ModelConfig: spatial_graph needs 3 position columns")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"ModelConfig: dropout must be in [0, 1), got {self.dropout}")
        object.__setattr__(self, "edge_dims", tuple(int(d) for d in self.edge_dims))
        object.__setattr__(self, "head_dims", tuple(int(d) for d in self.head_dims))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["edge_dims"], d["head_dims"] = list(self.edge_dims), list(self.head_dims)
        return d

    @staticmethod
    def from_dict(d: dict) -> ModelConfig:
        d = dict(d)
        d.setdefault("spatial_graph", False)  # models saved before it existed
        d["edge_dims"] = tuple(d["edge_dims"])
        d["head_dims"] = tuple(d["head_dims"])
        return ModelConfig(**d)


def knn(x: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, k) indices of each node's k nearest nodes (itself included) by Euclidean distance.

    Args:
        x: (B, N, C) node attributes.
    """
    d = torch.cdist(x, x)  # (B, N, N)
    return d.topk(min(k, x.shape[1]), dim=2, largest=False).indices


def gather_neighbours(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, N, k, C) attributes of each node's neighbours; x (B, N, C), idx (B, N, k)."""
    B, N, k = idx.shape
    return _take_rows(x, idx).reshape(B, N, k, x.shape[2])


def _take_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, *idx.shape[1:], C) rows ``x[b, idx[b, ...]]`` of x (B, N, C), as one
    ``index_select`` of whole rows: ``torch.gather`` with a channel-expanded index reads an
    index per value and was 5-10 times slower on a CPU for these shapes."""
    B, N, C = x.shape
    offsets = (torch.arange(B, device=idx.device) * N).reshape(B, *([1] * (idx.ndim - 1)))
    rows = (idx + offsets).reshape(-1)
    return x.reshape(B * N, C).index_select(0, rows).reshape(*idx.shape, C)


class EdgeConv(nn.Module):
    """``x_i' = max_j act(BN(W [x_i, x_j - x_i]))`` over the k-NN graph of ``x`` (self included).

    Three implementations of the same function (same weights, same outputs and gradients up
    to rounding), chosen by ``mode``:

    - ``"naive"``: the textbook form: build every edge feature ``[x_i, x_j - x_i]``
      (B, N, k, 2C), apply the linear layer per edge, BN and activation per edge, max over j.
    - ``"split"``: ``W [x_i, x_j - x_i] = (W_a - W_b) x_i + W_b x_j``: the two products are
      computed per node, before the neighbour gather; BN and activation still run per edge.
    - ``"fused"``: as ``"split"``, and BN followed by LeakyReLU is monotonic in each channel
      (increasing where the BN scale is >= 0, decreasing where it is < 0), so the max over
      neighbours is taken *before* it: ``max_j f(a_i + b_j) = f(a_i + max_j b_j)`` (``min``
      for negative scales). BN's batch statistics are still those over all edges, computed in
      closed form from per-node sums (each node's in-degree and neighbour sum), so training
      mode matches the edge-wise form too. Only one gather and two reductions touch edges.

    Args:
        in_dim, out_dim: attribute widths C and C'.
        k: neighbours (self included).
        mode: one of :data:`EDGE_MODES`.
    """

    def __init__(self, in_dim: int, out_dim: int, *, k: int, mode: str = "fused") -> None:
        super().__init__()
        if mode not in EDGE_MODES:
            raise ConfigError(f"EdgeConv mode must be one of {EDGE_MODES}, got {mode!r}")
        self.k, self.mode = k, mode
        self.linear = nn.Linear(2 * in_dim, out_dim, bias=False)
        self.bn = nn.BatchNorm1d(out_dim)
        self.act = nn.LeakyReLU(0.2)

    def forward(self, x: torch.Tensor, idx: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, C) -> (B, N, C'); ``idx`` (B, N, k): a given graph (default: k-NN of x)."""
        C = x.shape[2]
        if idx is None:
            idx = knn(x, self.k)
        if self.mode == "naive":
            xj = gather_neighbours(x, idx)
            xi = x[:, :, None, :].expand_as(xj)
            e = self.linear(torch.cat([xi, xj - xi], dim=3))
            return self._bn_act(e.reshape(-1, e.shape[3])).reshape(e.shape).amax(dim=2)
        w_a, w_b = self.linear.weight[:, :C], self.linear.weight[:, C:]
        a = x @ (w_a - w_b).T  # (B, N, C') centre part
        b = x @ w_b.T  # (B, N, C') neighbour part
        if self.mode == "split":
            e = a[:, :, None, :] + gather_neighbours(b, idx)
            return self._bn_act(e.reshape(-1, e.shape[3])).reshape(e.shape).amax(dim=2)
        return self._fused(a, b, idx)

    def _bn_act(self, e: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(e))

    def _fused(self, a: torch.Tensor, b: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        bn = self.bn
        B, N, k = idx.shape
        sign = torch.where(bn.weight >= 0, 1.0, -1.0).to(b.dtype)  # (C',)
        sb = b * sign
        if torch.is_grad_enabled() and (a.requires_grad or sb.requires_grad):
            with torch.no_grad():  # which neighbour is extreme, per node and channel
                j = _argmax_neighbour(sb, idx)  # (B, N, C') node index
            # A (B, N, C') gather: autograd never sees the (B, N, k, C') edge tensor.
            z = a + sign * torch.gather(sb, 1, j)
        else:  # no gradient to route: the extreme values alone (the same numbers)
            z = a + sign * _neighbour_rows(sb, idx).amax(dim=1)
        if bn.training:
            adj = torch.zeros(B, N, N, dtype=b.dtype, device=b.device)
            adj.scatter_(2, idx, 1.0)  # adj[b, i, j] = 1 if j is a neighbour of i
            n = B * N * k  # edges in the batch
            indeg = adj.sum(1)[..., None]  # (B, N, 1)
            nb_sum = adj @ b  # (B, N, C') sum of b_j over i's neighbours
            mean = (k * a.sum((0, 1)) + (indeg * b).sum((0, 1))) / n
            sq = (
                k * (a * a).sum((0, 1)) + 2 * (a * nb_sum).sum((0, 1)) + (indeg * b * b).sum((0, 1))
            )
            var = (sq / n - mean * mean).clamp(min=0)
            if bn.track_running_stats:
                with torch.no_grad():
                    bn.num_batches_tracked.add_(1)
                    m = (
                        bn.momentum
                        if bn.momentum is not None
                        else 1.0 / float(bn.num_batches_tracked)
                    )
                    bn.running_mean.mul_(1 - m).add_(m * mean.detach())
                    bn.running_var.mul_(1 - m).add_(m * var.detach() * n / max(n - 1, 1))
        else:
            mean, var = bn.running_mean, bn.running_var
        y = (z - mean) * torch.rsqrt(var + bn.eps) * bn.weight + bn.bias
        return self.act(y)


def _neighbour_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, k, N, C) rows of x (B, N, C) at each node's neighbours, neighbour-major (a
    reduction over them runs over k contiguous slices)."""
    return _take_rows(x, idx.transpose(1, 2))


def _argmax_neighbour(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, N, C) index of the neighbour (of the k in ``idx``, (B, N, k)) where each channel
    of ``x`` (B, N, C) is largest, the first of ties. The neighbours' values are laid out
    neighbour-major within each graph, (B, k, N, C), so the max and the first index reaching
    it are plain reductions over k contiguous slices: a max with indices over a middle
    dimension was several times slower on a CPU."""
    k = idx.shape[2]
    vals = _neighbour_rows(x, idx)  # (B, k, N, C)
    # k - (first index of the maximum) as the max of descending weights where it is reached.
    small = torch.int8 if k < 128 else torch.int32
    down = torch.arange(k, 0, -1, dtype=small, device=x.device)[None, :, None, None]
    hit = (vals == vals.amax(dim=1, keepdim=True)).to(small) * down
    return torch.gather(idx, 2, k - hit.amax(dim=1).long())


def _mlp_block(i: int, o: int) -> list[nn.Module]:
    return [nn.Linear(i, o, bias=False), nn.BatchNorm1d(o), nn.LeakyReLU(0.2)]


class _NodeBlock(nn.Module):
    """Linear + BN + LeakyReLU applied to every node of (B, N, C)."""

    def __init__(self, i: int, o: int) -> None:
        super().__init__()
        self.linear, self.bn, self.act = (
            nn.Linear(i, o, bias=False),
            nn.BatchNorm1d(o),
            nn.LeakyReLU(0.2),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, _ = x.shape
        return self.act(self.bn(self.linear(x).reshape(B * N, -1))).reshape(B, N, -1)


class GraphClassifier(nn.Module):
    """DGCNN-style classifier of small voxel graphs.

    Example:
        >>> cfg = ModelConfig(in_dim=32, n_classes=5)
        >>> net = GraphClassifier(cfg).eval()
        >>> net(torch.randn(4, 30, 32)).shape
        torch.Size([4, 5])
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.proj = _NodeBlock(c.in_dim, c.proj_dim) if c.proj_dim > 0 else None
        dims = [c.proj_dim if c.proj_dim > 0 else c.in_dim, *c.edge_dims]
        self.edges = nn.ModuleList(
            EdgeConv(dims[i], dims[i + 1], k=c.k, mode=c.edge_mode) for i in range(len(c.edge_dims))
        )
        self.lift = _NodeBlock(sum(c.edge_dims), c.emb_dim)
        head: list[nn.Module] = []
        prev = 2 * c.emb_dim
        for h in c.head_dims:
            head += [*_mlp_block(prev, h), nn.Dropout(c.dropout)]
            prev = h
        self.head = nn.Sequential(*head[:-1])  # the embedding: no dropout after the last
        self.drop = nn.Dropout(c.dropout)
        self.out = nn.Linear(prev, c.n_classes)

    @property
    def n_classes(self) -> int:
        return self.out.out_features

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, in_dim) node attributes -> (B, head_dims[-1]) graph embeddings."""
        if x.ndim != 3 or x.shape[2] != self.config.in_dim:
            raise ShapeError(f"graphs: expected (B, N, {self.config.in_dim}), got {tuple(x.shape)}")
        h = self.proj(x) if self.proj is not None else x
        # The first graph: the nodes' 3D neighbourhood, or k-NN in the projected attributes.
        idx = knn(x[..., -3:], self.config.k) if self.config.spatial_graph else None
        outs = []
        for layer in self.edges:
            h = layer(h, idx)
            idx = None
            outs.append(h)
        h = self.lift(torch.cat(outs, dim=2))
        pooled = torch.cat([h.amax(dim=1), h.mean(dim=1)], dim=1)
        return self.head(pooled)

    def classify(self, emb: torch.Tensor) -> torch.Tensor:
        """(B, E) embeddings -> (B, n_classes) logits."""
        return self.out(self.drop(emb))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, in_dim) -> (B, n_classes) logits."""
        return self.classify(self.embed(x))

    def grow(self, n_classes: int, *, generator: torch.Generator | None = None) -> None:
        """Widen the output layer to ``n_classes``, keeping the rows of existing classes.

        New rows start small (N(0, 0.01)) with the null class's bias minus 2, so a new
        class begins as unlikely and the old decisions are not disturbed before fine-tuning.
        """
        old = self.out
        if n_classes < old.out_features:
            raise ConfigError(f"cannot shrink the output from {old.out_features} to {n_classes}")
        if n_classes == old.out_features:
            return
        new = nn.Linear(old.in_features, n_classes).to(old.weight.device, old.weight.dtype)
        with torch.no_grad():
            w = torch.randn(n_classes - old.out_features, old.in_features, generator=generator).to(
                new.weight
            )
            new.weight[: old.out_features] = old.weight
            new.weight[old.out_features :] = 0.01 * w
            new.bias[: old.out_features] = old.bias
            new.bias[old.out_features :] = old.bias[0] - 2.0
        self.out = new
        self.config = ModelConfig.from_dict({**self.config.to_dict(), "n_classes": n_classes})


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


__all__ = [
    "EDGE_MODES",
    "EdgeConv",
    "GraphClassifier",
    "ModelConfig",
    "count_parameters",
    "gather_neighbours",
    "knn",
]
