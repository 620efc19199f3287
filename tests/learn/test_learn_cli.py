"""``insitu label / learn / diff`` on a store holding the day-1 and day-2 scenes."""

from __future__ import annotations

import json

import pytest

from insitu.cli import main


@pytest.fixture(scope="module")
def store_dir(store_of_days, tmp_path_factory):
    return store_of_days(tmp_path_factory.mktemp("cli_store"))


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


def test_diff_carries_names_merges_and_labels_over(days, store_of_days, tmp_path, capsys):
    """`insitu diff` gives each object found on v001 the name, label and merge it had on
    v000; `insitu objects` shows them; running the diff again adds nothing."""
    d = ["--data", str(store_of_days(tmp_path / "data"))]
    truth = {c.instance_id: c.state for c in days["changes"]}
    stay = [k for k, i in days["tracked"].items() if truth[i] == "unchanged"]
    assert main(["label", *d, "room", "rename", stay[0], "Joe's chair", "--version", "v000"]) == 0
    assert main(["label", *d, "room", "remember", *stay[1:3], "--version", "v000"]) == 0
    assert main(["learn", *d, "room", "--device", "cpu", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["diff", *d, "room", "v000", "v001", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    joe = next(o for o in res["objects"] if o["key"] == stay[0])
    assert joe["state"] == "unchanged" and joe["name"] == "Joe's chair", joe
    carried = res["carried_over"]
    assert {"action": "rename", "key": joe["matched"], "name": "Joe's chair"}.items() <= next(
        a for a in carried if a["action"] == "rename"
    ).items()
    assert main(["objects", *d, "room", "--version", "v001", "--json"]) == 0
    objs = {o["key"]: o for o in json.loads(capsys.readouterr().out)}
    assert objs[joe["matched"]]["name"] == "Joe's chair" and objs[joe["matched"]]["remembered"]
    assert main(["objects", *d, "room", "--version", "v001"]) == 0
    assert f"Joe's chair ({joe['matched']})" in capsys.readouterr().out
    assert main(["diff", *d, "room", "v000", "v001", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["carried_over"] == []
