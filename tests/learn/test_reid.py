"""Re-identification on the training version and the open-set rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from insitu.errors import ConfigError
from insitu.learn.actions import Personalization
from insitu.learn.reid import identify
from insitu.learn.train import TrainConfig, TrainingSource, train_model


def drop_objects(scene, keys):
    """The scene without the objects ``keys`` (their voxels belong to no object)."""
    gone = {scene.object(k).object_id for k in keys}
    vo = np.where(np.isin(scene.voxel_object, list(gone)), 0, scene.voxel_object)
    return dataclasses.replace(
        scene, voxel_object=vo, objects=[o for o in scene.objects if o.object_id not in gone]
    )


def test_every_remembered_object_identifies_as_itself(days, trained):
    model = trained.model
    ids = {i.key: i for i in identify(model, days["taught"])}
    for key, t in days["pers"].tracked.items():
        i = ids[key]
        assert i.known and i.index == model.labels.index_of(t.label), i
        assert i.softmax_index == i.index
    for o in days["taught"].objects:
        if o.stuff:
            assert ids[o.key].index == 0


def test_calibration_is_between_resampling_and_separation(trained):
    rule = trained.model.openset
    assert 0 < rule["d_in"] < rule["threshold"] < rule["d_between"]
    assert rule["threshold"] == pytest.approx(np.sqrt(rule["d_in"] * rule["d_between"]))


def test_never_trained_class_is_new(days):
    """Vase and teddy bear are left out of training altogether (neither positive nor null):
    the open-set rule must call them unknown rather than force them into a class."""
    held = [k for k in days["pers"].keys if k.split(":")[0] in ("vase", "teddy bear")]
    assert len(held) == 2
    scene = drop_objects(days["taught"], held)
    pers = Personalization({k: t for k, t in days["pers"].tracked.items() if k not in held})
    cfg = TrainConfig(seed=0, device="cpu", progress=False, graphs_per_class=32, cooldown_epochs=5)
    model = train_model(TrainingSource(scene, pers, "v000"), config=cfg).model
    ids = {i.key: i for i in identify(model, days["taught"])}
    for k in held:
        assert not ids[k].known, ids[k]
        assert ids[k].distance > ids[k].threshold
    for k in pers.keys:
        assert ids[k].index == model.labels.index_of(pers.tracked[k].label)


def test_refuses_other_features(days, trained):
    other = dataclasses.replace(days["taught"], encoder_name="openclip:other")
    with pytest.raises(ConfigError, match="encoded with"):
        identify(trained.model, other)
