"""Training: stop rule, determinism, progress, time budget, incremental fine-tuning."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from insitu.errors import ConfigError
from insitu.learn.actions import Personalization, replay
from insitu.learn.reid import identify
from insitu.learn.train import TrainConfig, TrainingSource, train_model

SMALL = dict(
    max_epochs=3, graphs_per_class=8, time_budget_s=None, calibration_rounds=2,
    progress=False, device="cpu",
)  # fmt: skip


def _subset(days, n):
    keys = days["pers"].keys[:n]
    return Personalization({k: days["pers"].tracked[k] for k in keys})


class TestStopRule:
    def test_trained_to_target_plus_cooldown(self, trained):
        cfg = TrainConfig()
        assert trained.stopped == "accuracy"
        assert trained.accuracy >= cfg.target_accuracy
        accs = [h["accuracy"] for h in trained.history]
        first = next(i for i, a in enumerate(accs) if a >= cfg.target_accuracy)
        assert len(accs) == first + 1 + cfg.cooldown_epochs

    def test_time_budget(self, days):
        src = TrainingSource(days["taught"], _subset(days, 2))
        cfg = TrainConfig(**{**SMALL, "max_epochs": 50, "time_budget_s": 1e-3})
        res = train_model(src, config=cfg)
        assert res.stopped == "time" and res.epochs == 1


class TestDeterminism:
    def test_same_seed_same_weights(self, days):
        src = TrainingSource(days["taught"], _subset(days, 3))
        a = train_model(src, config=TrainConfig(seed=5, **SMALL)).model.net.state_dict()
        b = train_model(src, config=TrainConfig(seed=5, **SMALL)).model.net.state_dict()
        c = train_model(src, config=TrainConfig(seed=6, **SMALL)).model.net.state_dict()
        assert a.keys() == b.keys()
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
        assert any(not torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point())

    def test_progress_callback(self, days):
        seen = []
        src = TrainingSource(days["taught"], _subset(days, 2))
        train_model(src, config=TrainConfig(**SMALL), on_progress=lambda f, s: seen.append((f, s)))
        fracs = [f for f, _ in seen]
        assert fracs == sorted(fracs) and 0 <= fracs[0] and fracs[-1] == 1.0
        assert seen[-1][1] == "done" and {s for _, s in seen[:-1]} == {"train"}

    def test_node_attributes(self, days):
        """By default a node carries its feature, colour, normal and offset, and the first
        graph is the 3D neighbourhood; each part can be left out."""
        src = TrainingSource(days["taught"], _subset(days, 3))
        D = days["taught"].feature_dim
        model = train_model(src, config=TrainConfig(**SMALL)).model
        assert model.nodes.in_dim == D + 9 and model.net.config.spatial_graph
        assert len(identify(model, days["taught"], keys=_subset(days, 3).keys)) == 3
        cfg = TrainConfig(**SMALL, use_color=True, use_normal=False, use_offset=True)
        model = train_model(src, config=cfg).model
        assert model.nodes.in_dim == D + 6
        assert model.net.config.in_dim == model.nodes.in_dim
        cfg = TrainConfig(**SMALL, use_color=False, use_normal=False, use_offset=False)
        model = train_model(src, config=cfg).model
        assert model.nodes.in_dim == D and not model.net.config.spatial_graph
        assert len(identify(model, days["taught"], keys=_subset(days, 3).keys)) == 3

    def test_nothing_tracked(self, days):
        with pytest.raises(ConfigError, match="nothing to learn"):
            train_model(
                TrainingSource(days["taught"], Personalization()), config=TrainConfig(**SMALL)
            )


class TestIncremental:
    def test_fine_tune_grows_and_keeps_old_classes(self, days, trained):
        """Day 2: the found objects are carried forward and one added object is remembered;
        the removed object's class keeps training from the model's memory."""
        from insitu.learn.diff import diff_versions

        old = trained.model
        d = diff_versions(days["taught"], days["scene2"], old, days["pers"])
        added = max(d.new, key=lambda n: n.n_voxels).key
        log = [*d.carry_forward(), {"action": "remember", "key": added, "label": "v001/" + added}]
        sc2, pers2 = replay(days["scene2"], log)
        res = train_model(
            TrainingSource(sc2, pers2, "v001"),
            init=old,
            config=TrainConfig(seed=1, device="cpu", progress=False),
        )
        new = res.model
        assert len(new.labels) == len(old.labels) + 1
        assert [e.label for e in new.labels.entries[: len(old.labels)]] == [
            e.label for e in old.labels.entries
        ]
        assert new.net.n_classes == len(new.labels)
        assert old.net.n_classes == len(old.labels)  # the old model is untouched
        ids = {i.key: i for i in identify(new, sc2)}
        assert ids[added].index == new.labels.index_of("v001/" + added)
        for t in pers2.tracked.values():
            assert ids[t.key].index == new.labels.index_of(t.label), t
        missing = [o.key for o in d.by_state("missing")]
        assert missing
        for i in identify(new, days["taught"], keys=missing):
            assert i.index == new.labels.index_of(days["pers"].tracked[i.key].label)

    def test_forget_retires_a_class(self, days, trained):
        key = days["pers"].keys[0]
        log = [{"action": "remember", "key": k} for k in days["pers"].keys]
        log.append({"action": "forget", "key": key})
        sc, pers = replay(days["taught"], log)
        res = train_model(
            TrainingSource(sc, pers, "v000"),
            init=trained.model,
            config=TrainConfig(**{**SMALL, "max_epochs": 2}),
        )
        entry = res.model.labels.get(days["pers"].tracked[key].label)
        assert entry is not None and not entry.active
        preds = np.array([i.index for i in identify(res.model, sc)])
        assert entry.index not in preds
        assert entry.index not in res.model.memory["classes"]


def test_adam_follows_torch_optim_adams_trajectory():
    """The training's own Adam (no torch._dynamo import) moves a network's parameters
    exactly as torch.optim.Adam does, over steps where some parameters get no gradient."""
    from insitu.learn.model import GraphClassifier, ModelConfig
    from insitu.learn.train import Adam

    torch.manual_seed(0)
    ours = GraphClassifier(ModelConfig(in_dim=7, n_classes=3, k=4))
    theirs = GraphClassifier(ModelConfig(in_dim=7, n_classes=3, k=4))
    theirs.load_state_dict(ours.state_dict())
    start = [q.detach().clone() for q in ours.parameters()]
    opts = [Adam(ours.parameters(), lr=1e-2), torch.optim.Adam(theirs.parameters(), lr=1e-2)]
    x, y = torch.randn(6, 12, 7), torch.tensor([0, 1, 2, 0, 1, 2])
    for step in range(12):
        for net, opt in zip((ours, theirs), opts, strict=True):
            opt.zero_grad(set_to_none=True)
            torch.manual_seed(step)  # the same dropout masks for both
            torch.nn.functional.cross_entropy(net(x), y).backward()
            if step % 4 == 3:  # a parameter without a gradient this step is left alone
                next(net.parameters()).grad = None
            opt.step()
    for a, b in zip(ours.parameters(), theirs.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    moved = [not torch.equal(a, b) for a, b in zip(ours.parameters(), start, strict=True)]
    assert all(moved)
