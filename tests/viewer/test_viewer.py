"""The web viewer in Chromium against a live server: the token dialog, the rendered mesh,
search with its heat map and ranked list, rename and remember that persist across a reload,
and the diff view. Screenshots go to tests/artifacts/."""

from __future__ import annotations

import io

import httpx
import numpy as np
import pytest
from PIL import Image
from server_helpers import API, AUTH
from viewer_helpers import ARTIFACTS, login, wait_mesh

pytestmark = pytest.mark.xdist_group("viewer")


def canvas_pixels(page) -> np.ndarray:
    png = page.locator("#canvas").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float32)


def assert_rendered(px: np.ndarray) -> None:
    """Not blank: many distinct colours and real variance, beyond the clear colour."""
    flat = px.reshape(-1, 3)
    background = np.array([0x1C, 0x23, 0x26], np.float32)
    drawn = np.abs(flat - background).sum(axis=1) > 30
    assert drawn.mean() > 0.15, f"only {drawn.mean():.1%} of the canvas differs from the background"
    assert flat.std(axis=0).mean() > 10
    assert len(np.unique(flat[drawn].astype(np.uint8), axis=0)) > 200


def a_query(server) -> str:
    """The class of a thing (not stuff) in the demo's latest version."""
    with httpx.Client(base_url=server.url, headers=AUTH) as c:
        objs = c.get("/spaces/demo/versions/latest/objects", params={"stuff": False}).json()
    return max(objs["data"], key=lambda o: o["n_voxels"])["class_name"]


def test_page_is_offline_and_public(live_viewer):
    root = live_viewer.url.removesuffix(API)
    page = httpx.get(root + "/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert "http://" not in page.text and "https://" not in page.text  # no CDN
    for asset in ("app.js", "api.js", "view3d.js", "style.css", "vendor/three/three.module.min.js"):
        r = httpx.get(f"{root}/static/{asset}")
        assert r.status_code == 200, asset
    assert "javascript" in httpx.get(f"{root}/static/app.js").headers["content-type"]
    for bad in ("../routers/viewer.py", "..%2F..%2Fapp.py", "vendor", "nope.js"):
        assert httpx.get(f"{root}/static/{bad}").status_code == 404, bad
    assert httpx.get(f"{live_viewer.url}/spaces").status_code == 401  # the API stays locked


def test_token_once_and_mesh_rendered(page):
    login(page)
    assert page.locator("#token-dialog").is_hidden()
    assert page.locator("#space").input_value() == "demo"
    assert page.locator("#version").input_value() == "v001"
    assert_rendered(canvas_pixels(page))
    page.screenshot(path=str(ARTIFACTS / "viewer-mesh.png"))
    page.reload()  # the token is kept for the tab
    wait_mesh(page)
    assert page.locator("#token-dialog").is_hidden()
    page.select_option("#color", "class")
    wait_mesh(page, "color=class")
    assert_rendered(canvas_pixels(page))
    assert not page.errors, page.errors


def test_wrong_token_is_refused_readably(page):
    page.goto(page.root)
    page.fill("#token-input", "not-the-token-at-all")
    page.click("#token-ok")
    page.wait_for_function("document.getElementById('token-error').textContent.length > 0")
    assert "not the server" in page.locator("#token-error").text_content()
    assert page.locator("#token-dialog").is_visible()


def test_search_heat_map_and_ranked_list(page, live_viewer):
    login(page)
    before = canvas_pixels(page)
    page.fill("#search-text", a_query(live_viewer))
    page.click("#search-go")
    wait_mesh(page, "/search/mesh")
    after = canvas_pixels(page)
    assert_rendered(after)
    page.screenshot(path=str(ARTIFACTS / "viewer-heat.png"))
    # The heat map is blended over the fused colour: the relevant objects turn hot, the rest
    # shifts a little.
    delta = np.abs(after - before).sum(axis=2)
    assert (delta > 10).mean() > 0.05, (
        f"the heat map changed {(delta > 10).mean():.1%} of the pixels"
    )
    assert (delta > 40).sum() > 500
    items = page.locator("#results li.item")
    assert items.count() >= 1
    items.first.click()  # select it and fly to it
    page.wait_for_function("document.querySelector('#selection [data-key]') !== null")
    page.wait_for_timeout(900)  # the flight
    page.mouse.move(5, 5)
    page.screenshot(path=str(ARTIFACTS / "viewer-search.png"))
    assert not page.errors, page.errors


def test_rename_and_remember_persist(page, live_viewer):
    login(page)
    page.fill("#search-text", a_query(live_viewer))
    page.click("#search-go")
    wait_mesh(page, "/search/mesh")
    first = page.locator("#results li.item").first
    key = first.get_attribute("data-key")
    first.click()
    page.wait_for_function("document.querySelector('#selection [data-key]') !== null")
    page.click("#remember")
    page.locator(".msg", has_text="Remembered").wait_for()
    page.fill("#rename-text", "grandma's thing")
    page.click("#rename")
    page.locator(".msg", has_text="grandma's thing").wait_for()

    page.reload()
    wait_mesh(page)
    page.fill("#search-text", a_query(live_viewer))
    page.click("#search-go")
    wait_mesh(page, "/search/mesh")
    row = page.locator(f"#results li.item[data-key='{key}']")
    assert "grandma's thing" in row.text_content()
    row.click()
    sel = page.locator(f"#selection [data-key='{key}']")
    sel.wait_for()
    assert "remembered" in sel.text_content()
    assert page.locator("#forget").is_enabled() and page.locator("#remember").is_disabled()
    with httpx.Client(base_url=live_viewer.url, headers=AUTH) as c:
        obj = c.get(f"/spaces/demo/versions/v001/objects/{key}").json()
    assert obj["name"] == "grandma's thing" and obj["remembered"]

    page.click("#undo")  # the rename undone; still remembered
    page.locator(".msg", has_text="Undid").wait_for()
    assert "grandma" not in page.locator(f"#results li.item[data-key='{key}']").text_content()
    with httpx.Client(base_url=live_viewer.url, headers=AUTH) as c:
        obj = c.get(f"/spaces/demo/versions/v001/objects/{key}").json()
    assert obj["name"] is None and obj["remembered"]
    # Undo the remember too: v001 is left untaught, as the diff test below expects (what a
    # user taught on the later version itself is never overwritten by a carry-over).
    page.locator(".msg", has_text="Undid").wait_for(state="detached")
    page.click("#undo")
    page.locator(".msg", has_text="Undid").wait_for()
    with httpx.Client(base_url=live_viewer.url, headers=AUTH) as c:
        obj = c.get(f"/spaces/demo/versions/v001/objects/{key}").json()
    assert obj["name"] is None and not obj["remembered"]
    assert not page.errors, page.errors


def _teach_and_train(c: httpx.Client) -> dict:
    """Play a user on v000 through the API: remember its larger objects, name the largest;
    then train the space's model and wait for the job. Returns ``{v000 key: name}``."""
    import time

    objs = c.get("/spaces/demo/versions/v000/objects", params={"stuff": False}).json()["data"]
    big = sorted((o for o in objs if o["n_voxels"] >= 30), key=lambda o: -o["n_voxels"])
    names = {big[0]["key"]: "grandpa's chair"}
    c.post(
        f"/spaces/demo/versions/v000/objects/{big[0]['key']}/rename",
        json={"name": names[big[0]["key"]]},
    )
    for o in big[1:]:
        c.post(f"/spaces/demo/versions/v000/objects/{o['key']}/remember")
    job = c.post("/spaces/demo/learn", json={"versions": ["v000"]}).json()
    deadline = time.monotonic() + 300
    while not job["finished"] and time.monotonic() < deadline:
        time.sleep(0.2)
        job = c.get(f"/jobs/{job['id']}").json()
    assert job["state"] == "done", job
    return names


@pytest.fixture(scope="module")
def taught(live_viewer):
    with httpx.Client(base_url=live_viewer.url, headers=AUTH, timeout=60) as c:
        return _teach_and_train(c)


def test_diff_view_shows_the_servers_diff_and_carries_names_over(page, live_viewer, taught):
    """Against the live server's real diff: every remembered object is listed with the
    server's state, nothing fails, the missing one is drawn as a red contour, and the
    objects found on v001 keep their names from v000."""
    with httpx.Client(base_url=live_viewer.url, headers=AUTH, timeout=60) as c:
        truth = c.get("/spaces/demo/diff", params={"base": "v000", "version": "v001"}).json()
    login(page)
    before = canvas_pixels(page)
    page.select_option("#diff-base", "v000")
    page.select_option("#diff-version", "v001")
    page.click("#diff-go")
    n_rows = len(truth["objects"]) + len(truth["new"])
    page.wait_for_function(
        f"document.querySelectorAll('#diff-list li.item').length === {n_rows}"
        " && document.body.dataset.busy === '0' || document.querySelector('.msg.error') !== null",
        timeout=60_000,
    )
    assert page.locator(".msg.error").count() == 0, page.locator(".msg.error").all_text_contents()
    assert page.locator("#diff-legend").is_visible()
    states = page.locator("#diff-list li.item").evaluate_all("els => els.map(e => e.dataset.state)")
    expected = [o["state"] for o in truth["objects"]] + ["new"] * len(truth["new"])
    assert sorted(states) == sorted(expected)
    assert {"unchanged", "missing"} <= set(states), states  # the room lost one object
    ((named_key, name),) = taught.items()
    found = next(o for o in truth["objects"] if o["key"] == named_key)
    assert found["state"] in ("unchanged", "moved"), found
    assert name in page.locator("#diff-list").text_content()
    page.wait_for_timeout(300)
    overlays = page.evaluate("window.insitu.view.overlays.children.map(c => c.type)")
    assert "LineSegments" in overlays  # the missing object's hollow contour (or its box)
    after = canvas_pixels(page)
    red = (after[..., 0] > 200) & (after[..., 1] < 80) & (after[..., 2] < 110)
    assert red.sum() > 20 and not np.array_equal(before, after)
    page.screenshot(path=str(ARTIFACTS / "viewer-diff.png"))
    with httpx.Client(base_url=live_viewer.url, headers=AUTH) as c:
        now = c.get(f"/spaces/demo/versions/v001/objects/{found['matched']}").json()
    assert now["name"] == name and now["remembered"], now
    assert now["carried_from"] == {"version": "v000", "key": named_key}
    page.click("#diff-exit")
    page.wait_for_function("document.querySelectorAll('#diff-list li').length === 0")
    assert not page.errors, page.errors
