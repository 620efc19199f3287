"""``insitu label / learn / diff`` on a store holding the day-1 and day-2 scenes."""

from __future__ import annotations

import json

import pytest

from insitu.cli import main
from insitu.scene.io import save_scene
from insitu.store import Store


@pytest.fixture(scope="module")
def store_dir(days, tmp_path_factory):
    data = tmp_path_factory.mktemp("cli_store")
    with Store(data) as store:
        store.create_space("room")
        for scene in (days["scene1"], days["scene2"]):
            with store.new_version("room", capture_name="synthetic") as draft:
                save_scene(scene, draft.path)
                draft.manifest = {"encoder": scene.encoder_name}
    return data


def test_label_learn_diff(store_dir, days, capsys, tmp_path):
    d = ["--data", str(store_dir)]
    merges = [a for a in days["actions"] if a["action"] == "merge"]
    keys = [a["key"] for a in days["actions"] if a["action"] == "remember"][:2]
    assert main(["label", *d, "room", "merge", *merges[0]["keys"], "--version", "v000"]) == 0
    assert main(["label", *d, "room", "remember", *keys, "--version", "v000"]) == 0
    assert main(["label", *d, "room", "rename", keys[0], "my thing", "--version", "v000"]) == 0
    assert main(["label", *d, "room", "remember", "nothing:9", "--version", "v000"]) == 1
    capsys.readouterr()
    assert main(["label", *d, "room", "list", "--version", "v000"]) == 0
    listed = capsys.readouterr().out.strip().splitlines()
    assert len(listed) == 3
    last_id = int(listed[-1].split()[0])
    assert main(["label", *d, "room", "undo", str(last_id)]) == 0
    assert main(["label", *d, "room", "undo", str(last_id)]) == 1  # already undone

    args = ["learn", *d, "room", "--max-epochs", "4", "--device", "cpu", "--no-progress"]
    assert main(args) == 0
    assert "trained on v000" in capsys.readouterr().out
    out = tmp_path / "diff.glb"
    assert main(["diff", *d, "room", "v000", "v001", "--json", "--out", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["base"] == "v000" and res["version"] == "v001"
    assert {o["key"] for o in res["objects"]} == {merges[0]["keys"][0], *keys}
    assert all(o["state"] in ("unchanged", "moved", "missing") for o in res["objects"])
    assert out.is_file() and out.stat().st_size > 0
