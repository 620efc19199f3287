"""A small synthetic room processed with the oracle encoder (features whose truth is known)."""

from __future__ import annotations

import pytest

from insitu.capture import open_capture
from insitu.fusion import FusionConfig
from insitu.models.segment import ZeroShotSegmenter
from insitu.models.vocabulary import Vocabulary
from insitu.pipeline import process_frames
from insitu.synth import CLASS_NAMES, make_room, write_capture
from insitu.synth.oracle import OracleEncoder

VOXEL = 0.03


def synth_vocabulary() -> Vocabulary:
    names = tuple(CLASS_NAMES)
    return Vocabulary(names, tuple(n in ("floor", "wall", "ceiling") for n in names))


@pytest.fixture(scope="session")
def oracle_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("oracle_scene")
    room = make_room(11, n_objects=8)
    cap = write_capture(room, root / "day1", n_frames=30, width=240, height=180, seed=11)
    encoder = OracleEncoder(cap, dim=32, cell_px=2)
    segmenter = ZeroShotSegmenter(encoder, synth_vocabulary())
    scene, volume, _ = process_frames(
        open_capture(cap),
        encoder,
        segmenter,
        fusion=FusionConfig(voxel_size_m=VOXEL),
        progress=False,
    )
    return {
        "room": room,
        "capture": cap,
        "scene": scene,
        "volume": volume,
        "encoder": encoder,
        "segmenter": segmenter,
        "root": root,
    }
