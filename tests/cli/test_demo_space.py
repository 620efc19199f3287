"""``insitu demo`` (``make demo``) never deletes a user's space without being asked."""

from __future__ import annotations

import pytest

from insitu.cli.demo_cmds import demo_space_name
from insitu.errors import ConfigError
from insitu.store import Store


def test_an_existing_demo_space_is_kept_and_a_fresh_name_used(tmp_path, capsys):
    with Store(tmp_path / "data") as store:
        store.create_space("demo", description="my own notes")
        store.create_space("demo-2")
        assert demo_space_name(store, "demo", replace=False) == "demo-3"
        assert "is kept" in capsys.readouterr().out
        assert {s.name for s in store.list_spaces()} == {"demo", "demo-2"}
        assert store.get_space("demo").description == "my own notes"


def test_replace_deletes_only_when_asked(tmp_path, capsys):
    with Store(tmp_path / "data") as store:
        store.create_space("Demo")
        assert demo_space_name(store, "demo", replace=True) == "demo"
        assert "deleting the space 'Demo'" in capsys.readouterr().out
        assert store.list_spaces() == []
        assert demo_space_name(store, "fresh", replace=False) == "fresh"


def test_an_invalid_name_is_refused(tmp_path):
    with Store(tmp_path / "data") as store, pytest.raises(ConfigError, match="space name"):
        demo_space_name(store, "../x", replace=False)
