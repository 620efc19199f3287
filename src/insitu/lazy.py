"""Package attributes that load their module on first use (PEP 562).

A package whose ``__init__`` imports every submodule makes each of its users pay for all of
them: a search (a cold ``insitu query``) would load the fusion pipeline's numba kernels and
the in-situ model's training code to rank objects it reads from disk.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Mapping
from typing import Any


def lazy_attributes(package: str, modules: Mapping[str, Iterable[str]]) -> Callable[[str], Any]:
    """A module ``__getattr__`` for ``package``: ``modules`` maps each module to the names
    it provides; a name is imported from its module when first asked for (and kept in the
    package's namespace afterwards)."""
    import sys

    home = {name: mod for mod, names in modules.items() for name in names}

    def __getattr__(name: str) -> Any:
        mod = home.get(name)
        if mod is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(mod), name)
        setattr(sys.modules[package], name, value)
        return value

    return __getattr__
