# Types of the names `insitu.learn` loads on first use (lazy_loader.attach_stub reads
# this file at import time: every name here is served from its submodule).
from .actions import (
    ACTIONS,
    Personalization,
    Tracked,
    applicable,
    check_action,
    merge_objects,
    rename,
    replay,
    replay_applicable,
)
from .core import ClassEntry, InsituModel, LabelTable, NodeSpec
from .diff import Diff, DiffConfig, DiffView, ObjectDiff, diff_colors, diff_versions
from .model import EdgeConv, GraphClassifier, ModelConfig
from .persist import (
    MODEL_DIR,
    ModelFileError,
    install_model,
    load_model,
    save_model,
)
from .register import Registration, register_points, register_scenes
from .reid import Identification, identify
from .train import (
    TrainConfig,
    TrainingSource,
    TrainResult,
    train_model,
    training_sources,
)
