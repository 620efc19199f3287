"""Helpers of the browser tests (the fixtures are in conftest.py)."""

from __future__ import annotations

from pathlib import Path

from server_helpers import TOKEN

ARTIFACTS = Path(__file__).parents[1] / "artifacts"
"""Screenshots (git-ignored)."""


def login(page) -> None:
    """Open the viewer, give the token once, wait until the first mesh is shown."""
    page.goto(page.root)
    page.fill("#token-input", TOKEN)
    page.click("#token-ok")
    wait_mesh(page)


def wait_mesh(page, contains: str = "/mesh", timeout_ms: float = 30_000) -> None:
    page.wait_for_function(
        "([s]) => (document.body.dataset.mesh || '').includes(s) && document.body.dataset.busy === '0'",
        arg=[contains],
        timeout=timeout_ms,
    )
    page.wait_for_timeout(300)  # a few frames drawn
