"""What a first-time user meets in the viewer (Chromium against a live server): the room upright
on its estimated gravity, a heat map that stands out with a legend that says what its numbers
mean, selection and undo that follow the state, messages that name real commands, a sidebar
that holds long version names, and the API docs page sharing the viewer's token."""

from __future__ import annotations

import argparse
import re

import httpx
import numpy as np
import pytest
from server_helpers import AUTH
from test_viewer import a_query, canvas_pixels
from viewer_helpers import ARTIFACTS, login, wait_mesh

pytestmark = pytest.mark.xdist_group("viewer")


def search(page, text: str) -> None:
    page.fill("#search-text", text)
    page.click("#search-go")
    wait_mesh(page, "/search/mesh")


def select_first_result(page) -> str:
    first = page.locator("#results li.item").first
    key = first.get_attribute("data-key")
    first.click()
    page.locator(f"#selection [data-key='{key}']").wait_for()
    return key


def test_up_defaults_to_the_versions_gravity(page, live_viewer):
    with httpx.Client(base_url=live_viewer.url, headers=AUTH) as c:
        up = c.get("/spaces/demo/versions/v001").json()["up"]
    assert up is not None
    login(page)
    assert page.locator("#up").input_value() == "gravity"
    cam = np.array(page.evaluate("window.insitu.view.camera.up.toArray()"))
    assert np.degrees(np.arccos(np.clip(cam @ up, -1, 1))) < 0.1
    page.select_option("#up", "-y")
    cam = np.array(page.evaluate("window.insitu.view.camera.up.toArray()"))
    np.testing.assert_allclose(cam, [0, -1, 0], atol=1e-6)
    # Boxes stand upright on gravity: the selection's box lines run along the version's up.
    page.select_option("#up", "gravity")
    search(page, a_query(live_viewer))
    select_first_result(page)
    axes = page.evaluate(
        "window.insitu.view.marks.children.filter(c => c.type === 'LineSegments')"
        ".map(c => { const e = c.matrixWorld.elements; return [e[8], e[9], e[10]]; })"
    )
    assert axes, "no selection box drawn"
    for z in axes:
        z = np.asarray(z) / np.linalg.norm(z)
        assert abs(z @ up) > 0.999
    assert not page.errors, page.errors


def test_heat_map_stands_out_with_a_legend(page, live_viewer):
    login(page)
    text = a_query(live_viewer)
    search(page, text)
    with httpx.Client(base_url=live_viewer.url, headers=AUTH) as c:
        result = c.get("/spaces/demo/versions/v001/search", params={"text": text}).json()
    low, high = result["heat_low"], result["heat_high"]
    assert 0 < low < high <= 1
    legend = page.locator("#heat-legend")
    assert legend.is_visible() and text in legend.text_content()
    assert f"{low:.2f}" in legend.text_content() and f"{high:.2f}" in legend.text_content()
    help_text = page.locator("#heat-help").text_content()
    assert "standard deviations" in help_text and f"{low:.2f}" in help_text
    best = [o for o in result["objects"] if o["relevance"] >= low][:3]
    assert best, "the demo's own class should stand out"
    outlined = page.evaluate(
        "window.insitu.view.tops.children.filter(c => c.type === 'LineSegments').length"
    )
    assert outlined == len(best)
    # Contrast: the best object is drawn in strong colour, most of the room in grey.
    px = canvas_pixels(page)
    saturation = px.max(axis=2) - px.min(axis=2)
    drawn = np.abs(px - np.array([0x1C, 0x23, 0x26])).sum(axis=2) > 30
    centroid = next(
        o for o in page.evaluate("window.insitu.view.objects") if o["key"] == best[0]["key"]
    )["centroid"]
    at = page.evaluate("(p) => window.insitu.view.toScreen(p)", centroid)
    box = page.locator("#canvas").bounding_box()
    x, y = int(at["x"] - box["x"]), int(at["y"] - box["y"])
    patch = saturation[max(0, y - 12) : y + 12, max(0, x - 12) : x + 12]
    assert np.median(saturation[drawn]) < 20, "the room should recede (grey)"
    assert np.percentile(patch, 75) > 60, "the best object should be in strong colour"
    page.screenshot(path=str(ARTIFACTS / "viewer-heat-legend.png"))
    page.click("#search-clear")
    wait_mesh(page, "color=rgb")
    assert page.locator("#heat-legend").is_hidden()
    assert page.evaluate("window.insitu.view.tops.children.length") == 0
    assert not page.errors, page.errors


def test_clear_drops_the_old_score_from_the_selection(page, live_viewer):
    login(page)
    search(page, a_query(live_viewer))
    key = select_first_result(page)
    assert "score" in page.locator(f"#selection [data-key='{key}']").text_content()
    page.click("#search-clear")
    wait_mesh(page, "color=rgb")
    assert "score" not in page.locator(f"#selection [data-key='{key}']").text_content()
    assert not page.errors, page.errors


def test_switching_spaces_drops_the_selection_box(page, live_viewer):
    with httpx.Client(base_url=live_viewer.url, headers=AUTH) as c:
        assert c.post("/spaces", json={"name": "empty-room"}).status_code == 201
    try:
        login(page)
        search(page, a_query(live_viewer))
        select_first_result(page)
        assert page.evaluate("window.insitu.view.marks.children.length") > 0
        page.select_option("#space", "empty-room")
        page.wait_for_function("document.body.dataset.busy === '0' && !document.body.dataset.mesh")
        assert page.evaluate("window.insitu.view.marks.children.length") == 0
        assert page.evaluate("window.insitu.view.mesh") is None
        assert page.locator("#selection").text_content() == "Nothing selected."
        page.select_option("#space", "demo")
        wait_mesh(page)
        assert page.evaluate("window.insitu.view.marks.children.length") == 0
    finally:
        with httpx.Client(base_url=live_viewer.url, headers=AUTH) as c:
            c.delete("/spaces/empty-room")
    assert not page.errors, page.errors


def test_undo_follows_what_there_is_to_undo_and_rename_says_it_remembers(page, live_viewer):
    login(page)
    page.select_option("#version", "v000")
    wait_mesh(page, "/v000/")
    search(page, a_query(live_viewer))
    select_first_result(page)
    assert page.locator("#undo").is_disabled()  # this tab has done nothing here yet
    page.fill("#rename-text", "the old one")
    page.click("#rename")
    msg = page.locator(".msg", has_text="the old one")
    msg.wait_for()
    assert "remembered" in msg.text_content()
    page.wait_for_function("!document.getElementById('undo').disabled")
    page.click("#undo")
    page.locator(".msg", has_text="Undid").wait_for()
    page.wait_for_function("document.getElementById('undo').disabled")
    assert not page.errors, page.errors


def test_empty_data_message_names_real_commands(page):
    from insitu.cli import build_parser

    empty = {"data": [], "count": 0}
    page.route(re.compile(r".*/api/v1/spaces$"), lambda route: route.fulfill(json=empty))
    page.goto(page.root)
    page.fill("#token-input", "t")
    page.route(re.compile(r".*/api/v1/version$"), lambda route: route.fulfill(json={}))
    page.click("#token-ok")
    msg = page.locator(".msg", has_text="No spaces yet")
    msg.wait_for()
    text = msg.text_content()
    commands = re.findall(r"insitu ([a-z]+)", text)
    assert commands and "add" not in commands
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    known = sub.choices
    assert all(c in known for c in commands), (commands, sorted(known))


def test_diff_dropdowns_fit_the_sidebar(page):
    def long_names(route):
        body = route.fetch().json()
        for v in body["data"]:
            v["capture_name"] = "7scenes-redkitchen-seq-01-first-thousand-frames"
        route.fulfill(json=body)

    page.route(re.compile(r".*/api/v1/spaces/demo/versions$"), long_names)
    login(page)
    side = page.locator("#side").bounding_box()
    for sel in ("#diff-base", "#diff-version", "#diff-go"):
        b = page.locator(sel).bounding_box()
        assert b["x"] >= side["x"] and b["x"] + b["width"] <= side["x"] + side["width"], sel


def test_docs_page_uses_the_viewers_token_and_health_is_public(page, live_viewer):
    login(page)  # the token is given once, to the viewer
    page.goto(page.root + "api/v1/docs")
    page.wait_for_function("document.querySelectorAll('#ops .op').length > 5")
    ops = page.locator("#ops .op")
    texts = ops.evaluate_all("els => els.map(e => e.textContent)")
    health = next(t for t in texts if t.startswith("GET/api/v1/health "))
    spaces = next(t for t in texts if t.startswith("GET/api/v1/spaces "))
    assert "needs the bearer token" not in health
    assert "needs the bearer token" in spaces
    assert httpx.get(f"{live_viewer.url}/health").status_code == 200
