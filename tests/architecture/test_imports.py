"""The package's layering, read from its import statements (module-level and deferred ones
inside functions alike; ``if TYPE_CHECKING:`` blocks are for type checkers only).

- No import cycles among the modules under ``src/insitu``.
- The server never imports the CLI (the front ends share the library, not each other).
- The front ends run the space operations of :mod:`insitu.spaces`; they do not train, diff
  or replay labels themselves.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

SRC = Path(__file__).resolve().parents[2] / "src" / "insitu"


def _modules() -> dict[str, Path]:
    out = {}
    for p in SRC.rglob("*.py"):
        parts = list(p.relative_to(SRC.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _runtime_nodes(tree: ast.AST):
    """Every node outside ``if TYPE_CHECKING:`` blocks."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            stack.extend(node.orelse)
            continue
        yield node
        stack.extend(ast.iter_child_nodes(node))


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    found = set()
    for node in _runtime_nodes(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [f"{node.module}.{a.name}" for a in node.names]
            names = [n if n in modules else node.module for n in names]
        else:
            continue
        found.update(r for n in names if n.startswith("insitu") and (r := resolve(n)))
    return found


@pytest.fixture(scope="module")
def edges() -> list[tuple[str, str]]:
    modules = _modules()
    out = []
    for name, path in modules.items():
        # The root package's lazy attributes (insitu.open_space, the Python API) are not a
        # dependency of the modules that read insitu.__version__.
        if name != "insitu":
            out += [(name, dep) for dep in sorted(_imports(path, modules)) if dep != name]
    return out


def test_no_import_cycles(edges):
    names = sorted({n for e in edges for n in e})
    index = {n: i for i, n in enumerate(names)}
    rows, cols = np.array([[index[a], index[b]] for a, b in edges]).T
    adjacency = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(names),) * 2)
    _, component = connected_components(adjacency, directed=True, connection="strong")
    groups: dict[int, list[str]] = {}
    for name, c in zip(names, component, strict=True):
        groups.setdefault(int(c), []).append(name)
    cycles = [g for g in groups.values() if len(g) > 1]
    assert not cycles, f"import cycles: {cycles}"


def test_the_server_does_not_import_the_cli(edges):
    bad = [(a, b) for a, b in edges if a.startswith("insitu.server") and b.startswith("insitu.cli")]
    assert not bad


def test_front_ends_leave_operations_to_the_library(edges):
    """Training, diffs, label replay and model files are reached through insitu.spaces."""
    operations = ("insitu.learn.diff", "insitu.learn.persist", "insitu.learn.actions")
    bad = [
        (a, b)
        for a, b in edges
        if a.startswith(("insitu.server", "insitu.cli")) and b.startswith(operations)
    ]
    assert not bad, bad


def test_a_search_loads_neither_the_fusion_kernels_nor_the_training_code():
    """A cold `insitu query` pays for what a search runs: the store, the scene, the searcher
    (torch and the text model), not numba's kernels or the in-situ model's training."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from insitu.spaces import search\n"
        "from insitu.query import QueryConfig\n"
        "from insitu.cli import main\n"
        "from insitu.cli.space_cmds import run_query\n"
        "heavy = ('numba', 'insitu.pipeline', 'insitu.fusion.kernels_numba',\n"
        "         'insitu.scene.marching', 'insitu.learn.train', 'insitu.learn.diff')\n"
        "print([m for m in heavy if m in sys.modules])\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]", out
