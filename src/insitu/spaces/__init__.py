"""Operations on spaces: the one place where the library (capture, models, pipeline, scene,
query, learn) meets the store. The CLI, the server and the Python API call these and only
parse, format and transport.

- :mod:`~insitu.spaces.process`: a capture into a new version; a version's scene or volume.
- :mod:`~insitu.spaces.labels`: the user's actions (rename, remember, forget, merge, undo)
  and the objects as the user sees them.
- :mod:`~insitu.spaces.named_search`: search with the user's names and merges.
- :mod:`~insitu.spaces.learning`: the in-situ model, training, diff, carry-over.
- :mod:`~insitu.spaces.api`: :class:`Space`, the notebook-friendly handle on all of it.

The only state kept is derived and safe to lose: one loaded encoder per spec and the
searchers of a few recently searched versions (versions never change once written).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from insitu.lazy import lazy_attributes

# Each name loads with its module on first use, so that a search (a cold `insitu query`)
# imports the store, the scene and the searcher, not the fusion pipeline and its numba
# kernels (1.2 s).
__getattr__ = lazy_attributes(
    __name__,
    {
        "insitu.pipeline": ["ProcessOptions"],
        "insitu.spaces.api": ["Space", "open_space"],
        "insitu.spaces.encoders": ["cached_encoder", "loaded_encoder", "version_encoder_spec"],
        "insitu.spaces.labels": ["act", "apply_labels", "check_live", "current_objects", "undo"],
        "insitu.spaces.learning": [
            "DiffRun", "carry_over", "diff_mesh", "diff_space", "learn_space",
            "missing_mesh", "model_folder", "model_status",
        ],
        "insitu.spaces.named_search": ["search"],
        "insitu.spaces.process": [
            "VOLUME_DIR", "load_vocabulary", "open_scene", "open_volume", "process_capture",
        ],
    },
)  # fmt: skip

if TYPE_CHECKING:
    from insitu.pipeline import ProcessOptions
    from insitu.spaces.api import Space, open_space
    from insitu.spaces.encoders import cached_encoder, loaded_encoder, version_encoder_spec
    from insitu.spaces.labels import act, apply_labels, check_live, current_objects, undo
    from insitu.spaces.learning import (
        DiffRun,
        carry_over,
        diff_mesh,
        diff_space,
        learn_space,
        missing_mesh,
        model_folder,
        model_status,
    )
    from insitu.spaces.named_search import search
    from insitu.spaces.process import (
        VOLUME_DIR,
        load_vocabulary,
        open_scene,
        open_volume,
        process_capture,
    )

__all__ = [
    "VOLUME_DIR",
    "DiffRun",
    "ProcessOptions",
    "Space",
    "act",
    "apply_labels",
    "cached_encoder",
    "carry_over",
    "check_live",
    "current_objects",
    "diff_mesh",
    "diff_space",
    "learn_space",
    "load_vocabulary",
    "loaded_encoder",
    "missing_mesh",
    "model_folder",
    "model_status",
    "open_scene",
    "open_space",
    "open_volume",
    "process_capture",
    "search",
    "undo",
    "version_encoder_spec",
]
