"""Naming spaces and versions from the command line: suggestions for typos, an explicit
``--create`` for a new space, and deleting spaces and versions."""

from __future__ import annotations

import numpy as np
import pytest

from insitu.cli import main
from insitu.store import Store


def _store_with(data, spaces: dict[str, int]) -> None:
    """Spaces with that many small versions each (a stand-in for a processed scene)."""
    with Store(data) as store:
        for name, n in spaces.items():
            store.create_space(name)
            for _ in range(n):
                with store.new_version(name, capture_name="scan") as draft:
                    np.save(draft.path / "a.npy", np.zeros(3))
                    draft.manifest = {"encoder": "fake", "counts": {"objects": 0}}
                    draft.objects = []
            if n:
                store.add_label(name, "latest", "rename", {"key": "chair:0", "name": "Joe's"})


def test_a_mistyped_space_is_not_created_and_the_closest_is_suggested(redkitchen, tmp_path, capsys):
    data = tmp_path / "data"
    _store_with(data, {"kitchen": 1, "office": 0})
    args = ["process", str(redkitchen), "--max-frames", "1", "--data", str(data)]
    assert main([*args, "--space", "kitchn", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "no space named 'kitchn'" in err and "did you mean 'kitchen'?" in err
    assert "--create" in err
    assert [s.name for s in Store(data).list_spaces()] == ["kitchen", "office"]


def test_process_into_an_empty_store_needs_create(redkitchen, tmp_path, capsys):
    data = tmp_path / "data"
    args = ["process", str(redkitchen), "--max-frames", "1", "--data", str(data)]
    assert main([*args, "--space", "kitchen", "--no-progress"]) == 1
    assert "add --create" in capsys.readouterr().err
    assert Store(data).list_spaces() == []


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["query", "Kitchn", "a chair"], "did you mean 'kitchen'?"),
        (["objects", "kitchen", "--version", "lates"], "did you mean 'latest'?"),
        (["objects", "kitchen", "--version", "v7"], "(versions: v000, v001)"),
        (["versions", "list", "ofice"], "did you mean 'office'?"),
        (["spaces", "rm", "ofice", "--yes"], "did you mean 'office'?"),
        (["versions", "rm", "kitchen", "v001", "last", "--yes"], "did you mean 'latest'?"),
    ],
)
def test_unknown_names_suggest_the_closest(tmp_path, capsys, argv, message):
    data = tmp_path / "data"
    _store_with(data, {"kitchen": 2, "office": 1})
    assert main([*argv, "--data", str(data)]) == 1
    assert message in capsys.readouterr().err
    with Store(data) as store:  # nothing was deleted on the way
        assert [len(store.list_versions(s.name)) for s in store.list_spaces()] == [2, 1]


def test_spaces_rm_asks_for_yes_and_deletes_everything(tmp_path, capsys):
    data = tmp_path / "data"
    _store_with(data, {"kitchen": 2, "office": 1})
    assert main(["spaces", "rm", "kitchen", "--data", str(data)]) == 1  # not a terminal
    assert "without --yes" in capsys.readouterr().err
    assert (data / "kitchen").is_dir()
    assert main(["spaces", "--data", str(data), "rm", "kitchen", "--yes"]) == 0
    out = capsys.readouterr().out
    assert "deleted space 'kitchen' (2 versions, 1 labels)" in out
    assert not (data / "kitchen").exists()
    with Store(data) as store:
        assert [s.name for s in store.list_spaces()] == ["office"]
        store.create_space("kitchen")  # the name is free again, with nothing left over
        assert store.list_versions("kitchen") == []
    assert main(["spaces", "--data", str(data)]) == 0
    assert "kitchen: no versions" in capsys.readouterr().out


def test_versions_rm_deletes_only_the_named_versions(tmp_path, capsys):
    data = tmp_path / "data"
    _store_with(data, {"kitchen": 3})
    assert main(["versions", "rm", "kitchen", "v000", "2", "--data", str(data)]) == 1
    assert main(["versions", "rm", "kitchen", "v000", "2", "--yes", "--data", str(data)]) == 0
    assert "deleted kitchen v000, v002; kitchen keeps 1 versions" in capsys.readouterr().out
    with Store(data) as store:
        assert [v.name for v in store.list_versions("kitchen")] == ["v001"]
    assert not (data / "kitchen" / "v000").exists()
    assert main(["versions", "list", "kitchen", "--data", str(data)]) == 0
    out = capsys.readouterr().out
    assert "kitchen: 1 versions" in out and "v001" in out and "scan: 0 objects, 0 labels" in out


def test_a_space_with_a_running_job_is_not_deleted(tmp_path, capsys):
    data = tmp_path / "data"
    _store_with(data, {"kitchen": 1})
    with Store(data) as server:  # a live store (a server) with a job under way
        job = server.create_job("process", "kitchen")
        server.update_job(job.id, state="running")
        assert main(["spaces", "rm", "kitchen", "--yes", "--data", str(data)]) == 1
        assert f"unfinished jobs ({job.id})" in capsys.readouterr().err
        assert server.get_space("kitchen").n_versions == 1
