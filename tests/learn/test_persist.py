"""Saving and loading the in-situ model: identical predictions, refusal of bad files."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

from insitu.errors import NotFound
from insitu.learn.persist import ModelFileError, load_model, save_model
from insitu.learn.reid import identify


@pytest.fixture(scope="module")
def saved(trained, tmp_path_factory):
    return save_model(trained.model, tmp_path_factory.mktemp("model") / "m")


def test_files(saved):
    assert sorted(p.name for p in saved.iterdir()) == ["labels.json", "memory.npz", "model.pt"]
    header = json.loads((saved / "labels.json").read_text())
    assert header["labels"][0]["label"] == "__null__"
    state = torch.load(saved / "model.pt", weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in state.values())


def test_round_trip_gives_identical_predictions(saved, trained, days):
    back = load_model(saved, device="cpu")
    a, b = trained.model.net.state_dict(), back.net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert back.labels.to_list() == trained.model.labels.to_list()
    x = torch.randn(4, 30, back.nodes.in_dim, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(back.net.eval()(x), trained.model.net.eval()(x), rtol=0, atol=0)
    ia = identify(trained.model, days["scene2"], seed=3)
    ib = identify(back, days["scene2"], seed=3)
    assert [i.to_dict() for i in ia] == [i.to_dict() for i in ib]
    for k in ("attrs", "counts", "classes"):
        np.testing.assert_array_equal(back.memory[k], trained.model.memory[k])


def _copy(saved, tmp_path):
    import shutil

    dst = tmp_path / "copy"
    shutil.copytree(saved, dst)
    return dst


def test_refuses_mismatched_labels(saved, tmp_path):
    m = _copy(saved, tmp_path)
    h = json.loads((m / "labels.json").read_text())
    h["labels"] = h["labels"][:-1]
    (m / "labels.json").write_text(json.dumps(h))
    with pytest.raises(ModelFileError, match="outputs"):
        load_model(m, device="cpu")


def test_refuses_other_weights(saved, tmp_path):
    m = _copy(saved, tmp_path)
    state = torch.load(m / "model.pt", weights_only=True)
    state.pop(next(iter(state)))
    torch.save(state, m / "model.pt")
    with pytest.raises(ModelFileError, match="do not match"):
        load_model(m, device="cpu")


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_refuses_pickles(saved, tmp_path):
    m = _copy(saved, tmp_path)
    (m / "model.pt").write_bytes(pickle.dumps({"w": np.zeros(3)}))
    with pytest.raises(ModelFileError, match="weights-only"):
        load_model(m, device="cpu")


def test_refuses_other_formats_and_missing_files(saved, tmp_path):
    m = _copy(saved, tmp_path)
    (m / "memory.npz").unlink()
    with pytest.raises(ModelFileError, match="missing"):
        load_model(m, device="cpu")
    h = json.loads((m / "labels.json").read_text())
    (m / "labels.json").write_text(json.dumps({**h, "format_version": 99}))
    with pytest.raises(ModelFileError, match="format version"):
        load_model(m, device="cpu")
    with pytest.raises(NotFound):
        load_model(tmp_path / "nothing")
