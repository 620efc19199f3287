"""Synthetic room -> capture on disk -> fusion -> mesh -> evaluation against ground truth."""

from __future__ import annotations

import pytest

from insitu.capture import open_capture
from insitu.evaluation import evaluate
from insitu.fusion import FusionConfig, save_volume
from insitu.fusion.pipeline import fuse_frames
from insitu.synth import SensorEffects, make_room, write_capture

VOXEL = 0.04


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    root = tmp_path_factory.mktemp("roundtrip")
    room = make_room(3, n_objects=8)
    cap = write_capture(
        room,
        root / "cap",
        n_frames=24,
        width=160,
        height=120,
        seed=3,
        effects=SensorEffects.realistic(),
    )
    vol, stats = fuse_frames(open_capture(cap), FusionConfig(voxel_size_m=VOXEL), progress=False)
    save_volume(vol, root / "scene")
    return cap, root / "scene", stats


def test_reconstruction_is_within_one_voxel(fused):
    cap, scene, stats = fused
    assert stats.frames == 24
    rec = evaluate(cap, scene).sections["reconstruction"]
    assert rec["available"]
    assert rec["accuracy_mm"] < VOXEL * 1000
    assert rec["completeness_mm"] < VOXEL * 1000
    assert rec["completion_ratio"] > 0.8
    assert rec["observed_gt_fraction"] > 0.3


def test_stages_not_built_are_reported_not_faked(fused):
    cap, scene, _ = fused
    report = evaluate(cap, scene)
    for section in ("segmentation", "query", "reidentification"):
        assert report.sections[section]["available"] is False
    assert "not available" in report.table()
