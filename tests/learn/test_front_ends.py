"""One user's session (merge, rename, remember, forget, undo, learn, diff, carry-over,
search by name) played through the CLI, the HTTP API and the Python API on three copies of
one store: every front end runs the same operations of :mod:`insitu.spaces`, so all three
end with the same objects, names, model and diff, including after a crashed model swap and
after the encoder changed."""

from __future__ import annotations

import json
import re
import shutil
import time

import pytest
from fastapi.testclient import TestClient

import insitu
from insitu.cli import main
from insitu.learn.persist import MODEL_DIR
from insitu.learn.train import TrainConfig
from insitu.server import ServerSettings, create_app
from insitu.spaces import named_search

TOKEN = "front-end-token-0123456789"
API = "/api/v1"
EPOCHS = 12


def _plan(days):
    """The session's teaching on v000, from the ground truth."""
    truth = {c.instance_id: c.state for c in days["changes"]}
    merge = next(a["keys"] for a in days["actions"] if a["action"] == "merge")
    stay = [k for k, i in days["tracked"].items() if truth[i] == "unchanged" and k not in merge]
    return {"merge": merge, "joe": stay[0], "keep": stay[1], "dropped": stay[2]}


class Cli:
    def __init__(self, data, capsys):
        self.d, self.capsys = ["--data", str(data)], capsys

    def run(self, *args) -> str:
        self.capsys.readouterr()
        assert main([args[0], *self.d, *args[1:]]) == 0, self.capsys.readouterr().err
        return self.capsys.readouterr().out

    def teach(self, p):
        v = ["--version", "v000"]
        self.run("label", "room", "merge", *p["merge"], "--name", "recipe books", *v)
        self.run("label", "room", "rename", p["joe"], "Joe's chair", *v)
        self.run("label", "room", "remember", p["keep"], p["dropped"], *v)
        self.run("label", "room", "forget", p["dropped"], *v)
        self.run("label", "room", "undo", *v)  # the forget: the version's last action

    def learn(self, epochs=EPOCHS):
        out = self.run(
            "learn", "room", "--max-epochs", str(epochs), "--device", "cpu", "--no-progress"
        )
        return "fine-tuned" in out

    def diff(self):
        return json.loads(self.run("diff", "room", "v000", "v001", "--json"))

    def objects(self, version):
        got = json.loads(self.run("objects", "room", "--version", version, "--json"))
        return {o["key"]: (o["name"], o["remembered"]) for o in got}

    def search(self, text):
        first = self.run("query", "room", text, "--version", "v000").splitlines()[1]
        return re.search(r"\((\S+?)\)", first).group(1), "(by its name)" in first


class Http:
    def __init__(self, data, encoder):
        settings = ServerSettings(data=data, token=TOKEN, encoder=encoder.name, device="cpu")
        app = create_app(settings, encoder_factory=lambda _: encoder)
        self.client = TestClient(app, raise_server_exceptions=False)
        self.client.headers.update({"Authorization": f"Bearer {TOKEN}"})
        self.client.__enter__()

    def post(self, path, body=None):
        r = self.client.post(f"{API}/spaces/room{path}", json=body)
        assert r.status_code in (200, 202), r.text
        return r.json()

    def teach(self, p):
        objs = "/versions/v000/objects"
        self.post(f"{objs}/merge", {"keys": p["merge"], "name": "recipe books"})
        self.post(f"{objs}/{p['joe']}/rename", {"name": "Joe's chair"})
        self.post(f"{objs}/{p['keep']}/remember")
        self.post(f"{objs}/{p['dropped']}/remember")
        forgot = self.post(f"{objs}/{p['dropped']}/forget")
        self.post(f"{objs}/undo", {"label_id": forgot["label"]["id"]})

    def learn(self, epochs=EPOCHS):
        job = self.post("/learn", {"max_epochs": epochs})
        for _ in range(1200):
            job = self.client.get(f"{API}/jobs/{job['id']}").json()
            if job["finished"]:
                break
            time.sleep(0.05)
        assert job["state"] == "done", job
        return job["result"]["fine_tuned"]

    def diff(self):
        r = self.client.get(f"{API}/spaces/room/diff", params={"base": "v000", "version": "v001"})
        assert r.status_code == 200, r.text
        self.post("/diff/carry-over?base=v000&version=v001")
        return r.json()

    def objects(self, version):
        r = self.client.get(f"{API}/spaces/room/versions/{version}/objects")
        return {o["key"]: (o.get("name"), o["remembered"]) for o in r.json()["data"]}

    def search(self, text):
        r = self.client.get(f"{API}/spaces/room/versions/v000/search", params={"text": text})
        top = r.json()["objects"][0]
        assert top["label"] == top["name"] == "Joe's chair"
        return top["key"], top["by_name"]


class Python:
    def __init__(self, data, encoder):
        self.space = insitu.open_space("room", data)
        self.encoder = encoder

    def teach(self, p):
        s = self.space
        s.merge(*p["merge"], name="recipe books", version="v000")
        s.rename(p["joe"], "Joe's chair", version="v000")
        s.remember(p["keep"], p["dropped"], version="v000")
        s.forget(p["dropped"], version="v000")
        s.undo(version="v000")

    def learn(self, epochs=EPOCHS):
        cfg = TrainConfig(max_epochs=epochs, device="cpu", progress=False)
        return self.space.learn(config=cfg).model.meta["fine_tuned"]

    def diff(self):
        return self.space.diff("v000", "v001", carry_over=True).to_dict()

    def objects(self, version):
        return {o["key"]: (o.get("name"), o["remembered"]) for o in self.space.objects(version)}

    def search(self, text):
        from insitu.query import QueryConfig
        from insitu.spaces import search

        _, _, res = search(
            self.space.store,
            "room",
            text,
            version="v000",
            encoder=self.encoder,
            config=QueryConfig(top_k=3),
        )
        top = res.objects[0]
        return top.key, top.by_name


def _states(diff):
    return (
        sorted((o["key"], o["state"], o.get("matched"), o.get("name")) for o in diff["objects"]),
        sorted(n["key"] for n in diff["new"]),
    )


@pytest.fixture(scope="module")
def played(store_of_days, tmp_path_factory):
    """Stores taught through each front end (their CLI capture is per test)."""
    root = tmp_path_factory.mktemp("front_ends")
    return {name: store_of_days(root / name) for name in ("cli", "http", "python")}


def test_every_front_end_gives_the_same_objects_names_model_and_diff(
    days, played, capsys, monkeypatch
):
    plan = _plan(days)
    ends = {
        "cli": Cli(played["cli"], capsys),
        "http": Http(played["http"], days["encoder"]),
        "python": Python(played["python"], days["encoder"]),
    }
    for end in ends.values():
        end.teach(plan)
    objects = {name: end.objects("v000") for name, end in ends.items()}
    assert objects["cli"] == objects["http"] == objects["python"]
    v000 = objects["python"]
    assert v000[plan["merge"][0]] == ("recipe books", True)
    assert v000[plan["joe"]] == ("Joe's chair", True)
    assert v000[plan["dropped"]][1] and v000[plan["keep"]][1]  # the forget was undone
    assert plan["merge"][1] not in v000  # merged away

    # The CLI loads the version's encoder by its spec; the test's encoder has none.
    monkeypatch.setattr(named_search, "cached_encoder", lambda spec: days["encoder"])
    searched = {name: end.search("where is Joe's chair?") for name, end in ends.items()}
    assert searched == dict.fromkeys(ends, (plan["joe"], True))

    assert [end.learn() for end in ends.values()] == [False, False, False]
    diffs = {name: _states(end.diff()) for name, end in ends.items()}
    assert diffs["cli"] == diffs["http"] == diffs["python"]
    joe = next(o for o in diffs["python"][0] if o[0] == plan["joe"])
    assert joe[3] == "Joe's chair" and joe[2] is not None
    carried = {name: end.objects("v001") for name, end in ends.items()}
    assert carried["cli"] == carried["http"] == carried["python"]
    assert carried["python"][joe[2]] == ("Joe's chair", True)

    # A crash between the two renames of a model swap leaves only .model.old-<id>: every
    # front end finds it and diffs as before.
    for data in played.values():
        folder = data / "room" / MODEL_DIR
        shutil.move(folder, folder.with_name(f"{MODEL_DIR}.old-0123abcd"))
    assert {name: _states(end.diff()) for name, end in ends.items()} == diffs

    # Learning again fine-tunes that model; once the encoder changed, it starts afresh (what
    # is asked of these is how they start: an epoch each).
    assert [end.learn(epochs=1) for end in ends.values()] == [True, True, True]
    for data in played.values():
        header = data / "room" / MODEL_DIR / "labels.json"
        meta = json.loads(header.read_text())
        meta["meta"]["encoder"] = "another-encoder"
        header.write_text(json.dumps(meta))
    assert [end.learn(epochs=1) for end in ends.values()] == [False, False, False]
