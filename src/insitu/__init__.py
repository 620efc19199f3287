"""insitu: RGB-D scans to searchable, versioned virtual twins with in-situ object learning.

The package follows the data flow, one way:
``capture -> models -> fusion -> scene -> query / learn -> store -> server, cli``.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("insitu")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
