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

import lazy_loader

# Each name loads with its submodule on first use (the names: __init__.pyi): replaying a
# label log, as every search with the user's names does, needs the actions, not the
# network, training and diff code.
__getattr__, __dir__, __all__ = lazy_loader.attach_stub(__name__, __file__)
