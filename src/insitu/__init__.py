"""insitu: RGB-D scans to searchable, versioned virtual twins with in-situ object learning.

The package follows the data flow, one way:
``capture -> models -> fusion -> scene -> query / learn -> store -> server, cli``.
"""

from functools import cache

# Before torch or numba load: one thread budget, idle OpenMP threads that sleep (insitu.threads).
from insitu.threads import default_thread_environment

default_thread_environment()

__all__ = ["Space", "__version__", "open_space"]


@cache
def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("insitu")
    except PackageNotFoundError:  # running from a source tree without an install
        return "0.0.0+unknown"


def __getattr__(name: str):
    # Looked up on first use: importlib.metadata costs a fifth of `insitu --help`, and the
    # Python API (insitu.open_space) loads torch.
    if name == "__version__":
        return _version()
    if name in ("open_space", "Space"):
        from insitu import spaces

        return getattr(spaces, name)
    raise AttributeError(f"module 'insitu' has no attribute {name!r}")
