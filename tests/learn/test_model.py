"""The graph classifier: EdgeConv implementations agree, k-NN, growth of the output layer."""

from __future__ import annotations

import copy

import pytest
import torch

from insitu.errors import ConfigError, ShapeError
from insitu.learn.model import (
    EDGE_MODES,
    EdgeConv,
    GraphClassifier,
    ModelConfig,
    _argmax_neighbour,
    gather_neighbours,
    knn,
)


class TestKnn:
    def test_self_is_nearest_and_k_is_capped(self):
        x = torch.tensor([[[0.0], [1.0], [3.0], [7.0]]])
        idx = knn(x, 10)
        assert idx.shape == (1, 4, 4)
        assert idx[0, :, 0].tolist() == [0, 1, 2, 3]
        assert idx[0, 2, :2].tolist() == [2, 1]  # 3 -> itself, then 1 (distance 2)


class TestEdgeConv:
    @pytest.mark.parametrize("training", [True, False])
    def test_modes_compute_the_same_function(self, training):
        torch.manual_seed(0)
        base = EdgeConv(8, 12, k=5, mode="naive")
        with torch.no_grad():  # negative BN scales exercise the fused min/max switch
            base.bn.weight.copy_(torch.randn(12))
            base.bn.running_mean.copy_(torch.randn(12))
            base.bn.running_var.copy_(torch.rand(12) + 0.5)
        x = torch.randn(3, 10, 8)
        outs = {}
        for mode in EDGE_MODES:
            m = copy.deepcopy(base).train(training)
            m.mode = mode
            xx = x.clone().requires_grad_(True)
            y = m(xx)
            (y * torch.linspace(-1, 1, 12)).sum().backward()
            outs[mode] = (y.detach(), xx.grad, m.linear.weight.grad, m.bn.running_var.clone())
        for mode in ("split", "fused"):
            for a, b in zip(outs["naive"], outs[mode], strict=True):
                torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)

    @pytest.mark.parametrize("training", [True, False])
    def test_without_gradients_the_fused_path_gives_the_same_numbers(self, training):
        """Inference (calibration, a diff) takes the neighbours' extreme values without
        finding which neighbour holds them: the same outputs, bit for bit, and the same
        running statistics."""
        torch.manual_seed(2)
        base = EdgeConv(8, 12, k=5, mode="fused")
        with torch.no_grad():
            base.bn.weight.copy_(torch.randn(12))  # negative scales: the min side too
        x = torch.randn(3, 10, 8)
        with_grad, without = (
            copy.deepcopy(base).train(training),
            copy.deepcopy(base).train(training),
        )
        y = with_grad(x.clone().requires_grad_(True))
        with torch.no_grad():
            y0 = without(x)
        assert torch.equal(y.detach(), y0)
        assert torch.equal(with_grad.bn.running_var, without.bn.running_var)

    def test_extreme_neighbour_is_the_first_maximum(self):
        """The fused path's neighbour choice, on graphs with repeated nodes (a uniform draw
        repeats voxels): the node of each channel's maximum, the first of equal ones."""
        gen = torch.Generator().manual_seed(3)
        x = torch.randint(0, 4, (2, 9, 5), generator=gen).float()  # many ties
        x[:, 5] = x[:, 2]
        idx = torch.stack([torch.randperm(9, generator=gen)[:6] for _ in range(18)]).reshape(
            2, 9, 6
        )
        j = _argmax_neighbour(x, idx)
        vals = gather_neighbours(x, idx)  # (B, N, k, C)
        for b in range(2):
            for i in range(9):
                for c in range(5):
                    col = vals[b, i, :, c]
                    first = int(torch.nonzero(col == col.max())[0])
                    assert int(j[b, i, c]) == int(idx[b, i, first])

    def test_unknown_mode(self):
        with pytest.raises(ConfigError):
            EdgeConv(4, 4, k=3, mode="fast")


class TestGraphClassifier:
    def test_shapes_and_shape_error(self):
        net = GraphClassifier(ModelConfig(in_dim=6, n_classes=4)).eval()
        assert net(torch.randn(2, 30, 6)).shape == (2, 4)
        assert net.embed(torch.randn(2, 30, 6)).shape == (2, net.config.head_dims[-1])
        with pytest.raises(ShapeError, match=r"\(B, N, 6\)"):
            net(torch.randn(2, 30, 5))

    def test_grow_keeps_existing_outputs(self):
        torch.manual_seed(1)
        net = GraphClassifier(ModelConfig(in_dim=6, n_classes=3)).eval()
        x = torch.randn(4, 30, 6)
        before = net(x)
        net.grow(5)
        after = net(x)
        assert after.shape == (4, 5) and net.config.n_classes == 5
        torch.testing.assert_close(after[:, :3], before)
        with pytest.raises(ConfigError):
            net.grow(2)

    def test_config_round_trip(self):
        cfg = ModelConfig(in_dim=9, n_classes=7, edge_dims=(32, 48), emb_dim=64)
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg
        with pytest.raises(ConfigError):
            ModelConfig(in_dim=9, n_classes=7, dropout=1.0)
