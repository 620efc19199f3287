"""In-situ learning: user actions, the space's graph classifier, re-identification, diffs.

The flow for one space (``replay`` -> ``train_model`` -> ``save_model``; later
``load_model`` -> ``diff_versions``):

    >>> from insitu.learn import replay, train_model, TrainingSource, diff_versions
    >>> scene1, pers = replay(scene_v000, actions_v000)  # doctest: +SKIP
    >>> result = train_model(TrainingSource(scene1, pers, "v000"))  # doctest: +SKIP
    >>> diff = diff_versions(scene1, scene_v001, result.model, pers)  # doctest: +SKIP
    >>> diff.counts()  # doctest: +SKIP
    {'unchanged': 7, 'moved': 2, 'missing': 1, 'new': 2}

Modules: :mod:`~insitu.learn.actions` (merge, rename, remember, forget; replay of the
log), :mod:`~insitu.learn.model` (EdgeConv / DGCNN-style network),
:mod:`~insitu.learn.train` (graph sampling, training, fine-tuning),
:mod:`~insitu.learn.persist` (save / load; a space's model folder),
:mod:`~insitu.learn.reid` (classification with the open-set rule),
:mod:`~insitu.learn.register` (version-to-version registration, per-object motion),
:mod:`~insitu.learn.evidence` and :mod:`~insitu.learn.matching` (finding remembered
objects again), :mod:`~insitu.learn.diff` (unchanged / moved / missing / new, viewer
colours). Scoring against synthetic ground truth is
:mod:`insitu.evaluation.reidentification`.
"""

from typing import TYPE_CHECKING

from insitu.lazy import lazy_attributes

# Each name loads with its module on first use: replaying a label log (every search that
# applies the user's names) needs the actions, not the network, training and diff code.
__getattr__ = lazy_attributes(
    __name__,
    {
        "insitu.learn.actions": [
            "ACTIONS", "Personalization", "Tracked", "applicable", "check_action",
            "merge_objects", "rename", "replay", "replay_applicable",
        ],
        "insitu.learn.core": ["ClassEntry", "InsituModel", "LabelTable", "NodeSpec"],
        "insitu.learn.diff": [
            "Diff", "DiffConfig", "DiffView", "ObjectDiff", "diff_colors", "diff_versions",
        ],
        "insitu.learn.model": ["EdgeConv", "GraphClassifier", "ModelConfig"],
        "insitu.learn.persist": [
            "MODEL_DIR", "ModelFileError", "install_model", "load_model", "save_model",
        ],
        "insitu.learn.register": ["Registration", "register_points", "register_scenes"],
        "insitu.learn.reid": ["Identification", "identify"],
        "insitu.learn.train": [
            "TrainConfig", "TrainingSource", "TrainResult", "train_model", "training_sources",
        ],
    },
)  # fmt: skip

if TYPE_CHECKING:
    from insitu.learn.actions import (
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
    from insitu.learn.core import ClassEntry, InsituModel, LabelTable, NodeSpec
    from insitu.learn.diff import Diff, DiffConfig, DiffView, ObjectDiff, diff_colors, diff_versions
    from insitu.learn.model import EdgeConv, GraphClassifier, ModelConfig
    from insitu.learn.persist import (
        MODEL_DIR,
        ModelFileError,
        install_model,
        load_model,
        save_model,
    )
    from insitu.learn.register import Registration, register_points, register_scenes
    from insitu.learn.reid import Identification, identify
    from insitu.learn.train import (
        TrainConfig,
        TrainingSource,
        TrainResult,
        train_model,
        training_sources,
    )

__all__ = [
    "ACTIONS",
    "MODEL_DIR",
    "ClassEntry",
    "Diff",
    "DiffConfig",
    "DiffView",
    "EdgeConv",
    "GraphClassifier",
    "Identification",
    "InsituModel",
    "LabelTable",
    "ModelConfig",
    "ModelFileError",
    "NodeSpec",
    "ObjectDiff",
    "Personalization",
    "Registration",
    "Tracked",
    "TrainConfig",
    "TrainResult",
    "TrainingSource",
    "applicable",
    "check_action",
    "diff_colors",
    "diff_versions",
    "identify",
    "install_model",
    "load_model",
    "merge_objects",
    "register_points",
    "register_scenes",
    "rename",
    "replay",
    "replay_applicable",
    "save_model",
    "train_model",
    "training_sources",
]
