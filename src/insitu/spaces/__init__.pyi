# Types of the names `insitu.spaces` loads on first use (lazy_loader.attach_stub reads
# this file at import time: every name here is served from its submodule).
from .api import Space, open_space
from .encoders import cached_encoder, loaded_encoder, version_encoder_spec
from .labels import act, apply_labels, check_live, current_objects, undo
from .learning import (
    DiffRun,
    carry_over,
    diff_mesh,
    diff_space,
    learn_space,
    missing_mesh,
    model_folder,
    model_status,
)
from .named_search import search
from .process import (
    VOLUME_DIR,
    ProcessOptions,
    load_vocabulary,
    open_scene,
    open_volume,
    process_capture,
)
