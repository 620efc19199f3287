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

from insitu.pipeline import ProcessOptions
from insitu.spaces.api import Space, open_space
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
    cached_encoder,
    load_vocabulary,
    loaded_encoder,
    open_scene,
    open_volume,
    process_capture,
    version_encoder_spec,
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
