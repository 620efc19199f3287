"""Day-1 / day-2 synthetic rooms processed once per session with the oracle encoder, the
user's teaching on day 1 (from the ground truth), and one trained in-situ model."""

from __future__ import annotations

import pytest

from insitu.capture import open_capture
from insitu.evaluation.reidentification import teach_from_truth
from insitu.fusion import FusionConfig
from insitu.learn.actions import replay
from insitu.learn.train import TrainConfig, TrainingSource, train_model
from insitu.models.segment import ZeroShotSegmenter
from insitu.models.vocabulary import Vocabulary
from insitu.pipeline import process_frames
from insitu.synth import CLASS_NAMES, make_day2, make_room, write_capture
from insitu.synth.oracle import OracleEncoder

VOXEL = 0.03
SEED = 21


def synth_vocabulary() -> Vocabulary:
    names = tuple(CLASS_NAMES)
    return Vocabulary(names, tuple(n in ("floor", "wall", "ceiling") for n in names))


@pytest.fixture(scope="session")
def days(tmp_path_factory):
    """Day 1 and day 2 of one room: 2 objects moved, 1 removed, 2 added."""
    root = tmp_path_factory.mktemp("learn_days")
    room = make_room(SEED, n_objects=10)
    day2, changes = make_day2(room, SEED + 1, n_moved=2, n_removed=1, n_added=2)
    kw = dict(n_frames=30, width=240, height=180)
    cap1 = write_capture(room, root / "day1", seed=SEED, **kw)
    cap2 = write_capture(day2, root / "day2", seed=SEED + 1, **kw)
    encoder = OracleEncoder([cap1, cap2], dim=32, cell_px=2)
    segmenter = ZeroShotSegmenter(encoder, synth_vocabulary())
    scenes = [
        process_frames(
            open_capture(cap),
            encoder,
            segmenter,
            fusion=FusionConfig(voxel_size_m=VOXEL),
            progress=False,
        )[0]
        for cap in (cap1, cap2)
    ]
    actions, tracked = teach_from_truth(scenes[0], room)
    taught, pers = replay(scenes[0], actions)
    return {
        "room1": room,
        "room2": day2,
        "changes": changes,
        "scene1": scenes[0],
        "scene2": scenes[1],
        "actions": actions,
        "tracked": tracked,
        "taught": taught,
        "pers": pers,
        "encoder": encoder,
    }


@pytest.fixture(scope="session")
def trained(days):
    """The in-situ model trained on day 1 with the default settings (seed 0, CPU)."""
    src = TrainingSource(days["taught"], days["pers"], "v000")
    # No time budget: the stop rule alone ends training, so the model does not depend on how
    # busy the machine is.
    cfg = TrainConfig(seed=0, device="cpu", progress=False, time_budget_s=None)
    return train_model(src, config=cfg)


@pytest.fixture(scope="session")
def store_of_days(days):
    """``make(data)``: a store at ``data`` with the space ``room``, v000 = day 1 and v001 =
    day 2 (their scenes as processed above)."""
    from insitu.scene.io import save_scene
    from insitu.store import Store

    def make(data):
        with Store(data) as store:
            store.create_space("room")
            for scene in (days["scene1"], days["scene2"]):
                with store.new_version("room", capture_name="synthetic") as draft:
                    save_scene(scene, draft.path)
                    draft.manifest = {"encoder": scene.encoder_name}
        return data

    return make
