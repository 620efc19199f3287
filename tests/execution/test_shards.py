"""Shards fused apart and added up give the volume of the whole capture (no Ray needed)."""

from __future__ import annotations

import pytest
import torch
from execution_helpers import N_FRAMES, assert_same_volume, broken_copy

from insitu.capture import open_capture
from insitu.errors import ConfigError, InsituError
from insitu.execution import LocalBackend, ShardFuser, plan_shards
from insitu.fusion import ChannelSpec, FusionConfig, Volume
from insitu.models.base import FeatureMap
from insitu.spaces import load_vocabulary
from insitu.synth.oracle import OracleEncoder


def test_plan_shards_covers_every_frame_once():
    shards = plan_shards(20, 6)
    assert [(s.start, s.stop) for s in shards] == [(0, 6), (6, 12), (12, 18), (18, 20)]
    assert [s.index for s in shards] == [0, 1, 2, 3]
    assert plan_shards(3, 32)[0].n_frames == 3
    with pytest.raises(ConfigError, match="shard_frames"):
        plan_shards(10, 0)


@pytest.fixture(scope="module")
def oracle(capture):
    return OracleEncoder(capture, dim=16)


def test_reduced_shards_equal_the_local_volume(capture, options, oracle):
    vocab = load_vocabulary(options.vocabulary_file)
    whole = LocalBackend().fuse(capture, options, vocab, encoder=oracle, progress=False)
    fuser = ShardFuser(oracle, vocab, device="cpu")
    partials = []
    for shard in plan_shards(N_FRAMES, 7):
        report, partial = fuser.fuse(capture, options.capture, options.fusion, shard)
        assert report.error is None
        assert report.frames == shard.n_frames and report.nbytes > 0
        partials.append(partial)
    # A tree: ((0 + 1) + 2), the order Ray's reduction may take.
    total = fuser.merge(fuser.merge(partials[0], partials[1])[1], partials[2])[1]
    assert_same_volume(Volume.from_arrays(*total), whole.volume)


def test_merged_arrays_equal_the_volume_of_all_frames(capture):
    frames = list(open_capture(capture))
    cfg = FusionConfig(voxel_size_m=0.05)
    channels = (ChannelSpec("color", 3), ChannelSpec("feat", 4, pooled=True))
    a, b, whole = (Volume(cfg, channels=channels, device="cpu") for _ in range(3))
    fmap = FeatureMap.regular(torch.arange(12 * 16 * 4.0).reshape(12, 16, 4), frames[0].color_hw)
    for i, f in enumerate(frames[:8]):
        (a if i < 5 else b).integrate(f, maps={"feat": fmap})
        whole.integrate(f, maps={"feat": fmap})
    merged = Volume.from_arrays(*a.to_arrays()).merge_arrays_(*b.to_arrays())
    assert merged.channels["feat"].n_rows > 0
    assert_same_volume(merged, whole)
    assert_same_volume(a.merge_(b), whole)


def test_merge_refuses_other_voxel_size():
    a = Volume(FusionConfig(voxel_size_m=0.04), device="cpu")
    b = Volume(FusionConfig(voxel_size_m=0.05), device="cpu").to_arrays()
    with pytest.raises(InsituError, match="cannot merge"):
        a.merge_arrays_(*b)


def test_failing_frame_is_reported_with_its_index_and_cause(capture, options, oracle, tmp_path):
    broken = broken_copy(capture, tmp_path / "broken", frame=9)
    fuser = ShardFuser(oracle, load_vocabulary(options.vocabulary_file), device="cpu")
    shard = plan_shards(N_FRAMES, 6)[1]  # frames 6..11
    report, partial = fuser.fuse(broken, options.capture, options.fusion, shard)
    assert partial is None
    assert "shard 1, frame 9 (source frame 9)" in report.error
    assert "frame-000009.depth.png" in report.error
