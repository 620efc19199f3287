"""The same code on CUDA (skipped without a GPU)."""

from __future__ import annotations

import copy

import pytest
import torch

from insitu.learn.diff import diff_versions
from insitu.learn.model import EdgeConv
from insitu.learn.reid import identify
from insitu.learn.train import TrainConfig, TrainingSource, train_model

pytestmark = pytest.mark.gpu


def test_fused_edgeconv_matches_naive_on_cuda():
    torch.manual_seed(0)
    base = EdgeConv(16, 32, k=20, mode="naive").cuda()
    x = torch.randn(8, 30, 16, device="cuda")
    fused = copy.deepcopy(base)
    fused.mode = "fused"
    torch.testing.assert_close(fused(x), base(x), rtol=1e-4, atol=1e-4)


def test_train_identify_diff_on_cuda(days):
    src = TrainingSource(days["taught"], days["pers"], "v000")
    res = train_model(src, config=TrainConfig(seed=0, device="cuda", progress=False))
    model = res.model
    assert model.device.type == "cuda" and res.stopped == "accuracy"
    ids = {i.key: i for i in identify(model, days["taught"])}
    for key, t in days["pers"].tracked.items():
        assert ids[key].index == model.labels.index_of(t.label)
    d = diff_versions(days["taught"], days["scene2"], model, days["pers"])
    assert d.counts()["missing"] >= 1 and d.counts()["new"] >= 1
