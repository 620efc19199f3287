"""In-situ learning through the API: remember objects, train (a job), the model's status, the
diff of two versions, the last geometry of the missing objects, and the refusals."""

from __future__ import annotations

import io

import pytest
import trimesh
from server_helpers import API, client_for, copy_data, wait_job

from insitu.learn.persist import MODEL_DIR
from insitu.store import Store

HOME = f"{API}/spaces/home"
TRAIN = {"max_epochs": 60, "time_budget_s": 20}


@pytest.fixture(scope="module")
def fresh(synth, seeded, tmp_path_factory):
    """A client over a private copy of the seeded data (nothing remembered, no model)."""
    data = copy_data(seeded, tmp_path_factory.mktemp("learn") / "data")
    with client_for(synth, data) as c:
        yield c


@pytest.fixture(scope="module")
def trained(fresh):
    """``fresh`` after remembering the thing objects of v000 and training; (client, keys, job)."""
    c = fresh
    things = c.get(f"{HOME}/versions/v000/objects?stuff=false").json()["data"]
    assert len(things) >= 3
    keys = [o["key"] for o in things]
    c.post(f"{HOME}/versions/v000/objects/{keys[0]}/rename", json={"name": "my thing"})
    for key in keys[1:]:
        assert c.post(f"{HOME}/versions/v000/objects/{key}/remember").status_code == 200
    r = c.post(f"{HOME}/learn", json=TRAIN)
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["kind"] == "train" and job["space"] == "home"
    assert r.headers["Location"] == f"{API}/jobs/{job['id']}"
    done = wait_job(c, job["id"], timeout_s=60)
    assert done["state"] == "done", done
    return c, keys, done


def test_refusals_before_anything_is_remembered(fresh):
    c = fresh
    r = c.post(f"{HOME}/learn")
    assert r.status_code == 409 and "nothing to learn" in r.json()["detail"]
    model = c.get(f"{HOME}/model")
    assert model.status_code == 200
    assert model.json()["trained"] is False and model.json()["space"] == "home"
    assert model.json()["classes"] == [] and model.json()["trained_at"] is None
    r = c.get(f"{HOME}/diff?base=v000&version=v001")
    assert r.status_code == 409 and "no in-situ model" in r.json()["detail"]
    r = c.get(f"{HOME}/versions/v001/missing/mesh")
    assert r.status_code == 409 and "no in-situ model" in r.json()["detail"]
    assert c.post(f"{API}/spaces/nowhere/learn").status_code == 404
    assert c.get(f"{API}/spaces/nowhere/model").status_code == 404
    r = c.post(f"{HOME}/learn", json={"versions": ["v007"]})
    assert r.status_code == 404
    assert c.post(f"{HOME}/learn", json={"max_epochs": 0}).status_code == 422


def test_training_job_and_model(trained):
    c, keys, job = trained
    result = job["result"]
    assert result["epochs"] >= 1 and 0 <= result["accuracy"] <= 1
    assert result["versions"] == ["v000"] and result["fine_tuned"] is False
    assert job["progress"] == 1.0 and job["params"]["versions"] == ["v000"]
    model = c.get(f"{HOME}/model").json()
    assert model["trained"] is True and model["versions"] == ["v000"]
    assert model["epochs"] == result["epochs"] and model["trained_at"]
    by_key = {m["key"]: m for m in model["classes"]}
    assert set(by_key) == set(keys) and model["n_classes"] == len(keys)
    assert by_key[keys[0]]["name"] == "my thing"
    assert all(m["version"] == "v000" and m["active"] for m in model["classes"])
    # the model lives in a hidden folder of the space that the store leaves alone
    data = c.app.state.ctx.settings.data_dir
    assert (data / "home" / MODEL_DIR / "labels.json").is_file()
    assert not [p for p in (data / "home").iterdir() if p.name.startswith(f"{MODEL_DIR}.")]
    with Store(data) as store:
        report = store.recover()
        assert not report.ignored and not report.registered_versions
        assert [v.name for v in store.list_versions("home")] == ["v000", "v001"]


def test_diff(trained):
    c, keys, _ = trained
    r = c.get(f"{HOME}/diff?base=v000&version=latest")
    assert r.status_code == 200, r.text
    d = r.json()
    assert (d["space"], d["base"], d["version"]) == ("home", "v000", "v001")
    assert {o["key"] for o in d["objects"]} == set(keys)
    states = {o["key"]: o["state"] for o in d["objects"]}
    assert set(states.values()) <= {"unchanged", "moved", "missing"}
    assert "missing" in states.values()  # day 2 removes an object
    assert d["counts"]["missing"] == sum(s == "missing" for s in states.values())
    assert d["counts"]["new"] == len(d["new"])
    for o in d["objects"]:
        assert (o["matched"] is None) == (o["state"] == "missing")
    assert {"T_old_new", "residual_m"} <= set(d["registration"])
    assert d["model"]["versions"] == ["v000"]
    objects_v001 = {o["key"] for o in c.get(f"{HOME}/versions/v001/objects").json()["data"]}
    assert {n["key"] for n in d["new"]} <= objects_v001


def test_missing_mesh(trained):
    c, _, _ = trained
    d = c.get(f"{HOME}/diff?base=v000&version=v001").json()
    missing = [o["key"] for o in d["objects"] if o["state"] == "missing"]
    r = c.get(f"{HOME}/versions/v001/missing/mesh")  # base: the version before
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "model/gltf-binary"
    assert r.headers["X-Missing-Keys"].split(",") == missing
    glb = trimesh.load(io.BytesIO(r.content), file_type="glb", force="mesh")
    assert len(glb.faces) > 0 and int(r.headers["X-Vertex-Count"]) == len(glb.vertices)
    ply = c.get(f"{HOME}/versions/v001/missing/mesh?base=v000&format=ply")
    assert ply.status_code == 200 and ply.content.startswith(b"ply")


def test_diff_refusals(trained):
    c, _, _ = trained
    assert c.get(f"{HOME}/diff?base=v009").status_code == 404
    assert c.get(f"{HOME}/diff?base=v000&version=v005").status_code == 404
    assert c.get(f"{HOME}/diff?base=v000&version=v000").status_code == 422
    assert c.get(f"{HOME}/diff").status_code == 422  # base is required
    assert c.get(f"{HOME}/versions/v005/missing/mesh").status_code == 404
    r = c.get(f"{HOME}/versions/v000/missing/mesh")
    assert r.status_code == 409 and "first version" in r.json()["detail"]
    # nothing remembered on v001: nothing can be missing from v000 relative to it
    r = c.get(f"{HOME}/versions/v000/missing/mesh?base=v001")
    assert r.status_code == 404 and "missing" in r.json()["detail"]


def test_fine_tuning_keeps_the_classes(trained):
    c, keys, _ = trained
    d = c.get(f"{HOME}/diff?base=v000&version=v001").json()
    found = next(o for o in d["objects"] if o["matched"])
    body = {"label": found["label"]}
    r = c.post(f"{HOME}/versions/v001/objects/{found['matched']}/remember", json=body)
    assert r.status_code == 200
    job = c.post(f"{HOME}/learn", json=TRAIN).json()
    done = wait_job(c, job["id"], timeout_s=60)
    assert done["state"] == "done", done
    assert done["result"]["fine_tuned"] is True
    assert done["result"]["versions"] == ["v000", "v001"]
    model = c.get(f"{HOME}/model").json()
    assert {m["label"] for m in model["classes"]} == set(keys)
    assert model["versions"] == ["v000", "v001"]


def test_carry_over_gives_the_found_objects_their_names(trained):
    """After a diff, the objects found on v001 take what was taught on v000: their labels,
    names and merges, each label saying where it came from; a second call adds nothing and
    what the user taught on v001 itself is left as it is."""
    c, keys, _ = trained
    d = c.get(f"{HOME}/diff?base=v000&version=v001").json()
    named = next(o for o in d["objects"] if o["key"] == keys[0])
    assert named["name"] == "my thing" and named["matched"], named
    r = c.post(f"{HOME}/diff/carry-over?base=v000&version=v001")
    assert r.status_code == 200, r.text
    added = r.json()["added"]
    assert added and all(a["version"] == "v001" for a in added)
    assert all(a["payload"]["carried_from"]["version"] == "v000" for a in added)
    # the object remembered on v001 by hand (the fine-tuning test) keeps its own label only
    by_key = {a["payload"].get("key") for a in added}
    now = {o["key"]: o for o in c.get(f"{HOME}/versions/v001/objects").json()["data"]}
    found = [o for o in d["objects"] if o["matched"]]
    for o in found:
        assert now[o["matched"]]["remembered"], o
    mine = now[named["matched"]]
    if named["matched"] in by_key:  # carried over (not the one taught by hand on v001)
        assert mine["name"] == "my thing"
        assert mine["carried_from"] == {"version": "v000", "key": keys[0]}
    again = c.post(f"{HOME}/diff/carry-over?base=v000&version=v001").json()
    assert again["added"] == []
    assert c.post(f"{HOME}/diff/carry-over?base=v000&version=v000").status_code == 422
    assert c.post(f"{API}/spaces/nowhere/diff/carry-over?base=v000").status_code == 404
