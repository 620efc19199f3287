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

import lazy_loader

# Each name loads with its submodule on first use (the names: __init__.pyi), so that a
# search, a cold `insitu query`, imports the store, the scene and the searcher only, not
# the fusion pipeline's numba kernels or the in-situ model's training code.
__getattr__, __dir__, __all__ = lazy_loader.attach_stub(__name__, __file__)
