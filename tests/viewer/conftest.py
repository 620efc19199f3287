"""Fixtures of the browser tests: a space ``demo`` (day 1 and day 2 of a synthetic room,
processed with the test-only oracle encoder), one live server over it (the server tests'
launcher), and Chromium driven by Playwright.

The tests skip, saying why, when Playwright (the ``dev`` extra) or Debian's ``chromium``
(``apt-get install -y chromium``; ``make test`` installs it when it can) is missing.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest

SERVER_TESTS = Path(__file__).parents[1] / "server"
sys.path.insert(0, str(SERVER_TESTS))

from server_helpers import Synth, make_synth, seed_space  # noqa: E402
from test_live import launch  # noqa: E402
from viewer_helpers import ARTIFACTS  # noqa: E402

VOXEL = 0.05
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--disable-extensions",
]


def chromium_path() -> str | None:
    found = os.environ.get("INSITU_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
    return found if Path(found).is_file() else None


@pytest.fixture(scope="session")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip(
            "browser tests: Playwright for Python is not installed (pip install -e '.[dev]')"
        )
    exe = chromium_path()
    if exe is None:
        pytest.skip(
            "browser tests: Debian's chromium is not installed (apt-get install -y chromium; "
            "make test does it when run as root)"
        )
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


@pytest.fixture(scope="session")
def demo_synth(tmp_path_factory) -> Synth:
    root = tmp_path_factory.mktemp("viewer-synth")
    return make_synth(root, room_seed=7, n_objects=8, n_frames=16, width=240, height=180, seed=7)


@pytest.fixture(scope="session")
def live_viewer(demo_synth, tmp_path_factory):
    """A live server (token ``TOKEN``) over a data directory with the space ``demo``."""
    root = tmp_path_factory.mktemp("viewer-live")
    data = root / "data"
    description = "synthetic room: day 1 and day 2"
    seed_space(data, "demo", demo_synth, voxel=VOXEL, description=description)
    server = launch(demo_synth, data, root / "server.log")
    yield server
    server.stop()


@pytest.fixture
def page(browser, live_viewer):
    """A fresh browser tab (empty session storage) on the viewer, token not yet given."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    context = browser.new_context(viewport={"width": 1200, "height": 720})
    tab = context.new_page()
    tab.errors = []
    tab.on("pageerror", lambda e: tab.errors.append(str(e)))
    tab.on("console", lambda m: m.type == "error" and tab.errors.append(m.text))
    tab.root = f"http://127.0.0.1:{live_viewer.port}/"
    yield tab
    context.close()
