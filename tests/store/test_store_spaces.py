"""Data directory resolution, space names, space create/list/get/delete."""

from __future__ import annotations

import json

import platformdirs
import pytest
from store_helpers import write_version

from insitu.errors import ConfigError, Conflict, InsituError, NotFound
from insitu.store import DATA_ENV, Store, check_space_name, resolve_data_dir


class TestResolveDataDir:
    def test_argument_wins(self, tmp_path, monkeypatch):
        monkeypatch.setenv(DATA_ENV, str(tmp_path / "env"))
        assert resolve_data_dir(tmp_path / "arg") == tmp_path / "arg"
        assert resolve_data_dir(str(tmp_path / "arg")) == tmp_path / "arg"

    def test_environment_variable(self, tmp_path, monkeypatch):
        monkeypatch.setenv(DATA_ENV, str(tmp_path / "env"))
        assert resolve_data_dir() == tmp_path / "env"
        assert resolve_data_dir("") == tmp_path / "env"

    def test_platform_default(self, monkeypatch):
        monkeypatch.delenv(DATA_ENV, raising=False)
        expected = platformdirs.user_data_dir("insitu", appauthor=False)
        assert str(resolve_data_dir()) == expected
        monkeypatch.setenv(DATA_ENV, "")  # empty counts as unset
        assert str(resolve_data_dir()) == expected

    def test_tilde_and_relative(self, tmp_path, monkeypatch):
        monkeypatch.setenv("HOME", str(tmp_path))
        monkeypatch.chdir(tmp_path)
        assert resolve_data_dir("~/twins") == tmp_path / "twins"
        assert resolve_data_dir("rel") == tmp_path / "rel"

    def test_store_uses_environment(self, tmp_path, monkeypatch):
        monkeypatch.setenv(DATA_ENV, str(tmp_path / "env"))
        with Store() as store:
            store.create_space("a")
            assert store.data_dir == tmp_path / "env"
        assert (tmp_path / "env" / "insitu.sqlite").is_file()
        assert (tmp_path / "env" / "a" / "space.json").is_file()


class TestSpaceNames:
    @pytest.mark.parametrize("name", ["kitchen", "Office-2", "a", "lab_3.north", "9" * 64])
    def test_valid(self, name):
        assert check_space_name(name) == name

    @pytest.mark.parametrize(
        ("name", "why"),
        [
            ("", "1-64"),
            (".hidden", "starting with"),
            ("-x", "starting with"),
            ("a/b", "1-64"),
            ("a b", "1-64"),
            ("a..b", "'..'"),
            ("x" * 65, "1-64"),
            ("küche", "1-64"),
            ("insitu.sqlite-wal", "index file"),
        ],
    )
    def test_invalid(self, name, why):
        with pytest.raises(ConfigError, match="invalid space name") as exc:
            check_space_name(name)
        assert why in str(exc.value)

    def test_not_a_string(self):
        with pytest.raises(ConfigError, match="string"):
            check_space_name(3)

    def test_store_checks_names(self, store):
        with pytest.raises(ConfigError, match=r"'\.\./escape'"):
            store.create_space("../escape")
        with pytest.raises(ConfigError):
            store.get_space("a/b")


class TestSpaces:
    def test_create_list_get(self, store, data_dir):
        kitchen = store.create_space("kitchen", description="ground floor")
        store.create_space("attic")
        assert kitchen.name == "kitchen"
        assert kitchen.description == "ground floor"
        assert kitchen.path == data_dir / "kitchen"
        assert kitchen.n_versions == 0
        meta = json.loads((data_dir / "kitchen" / "space.json").read_text())
        assert meta["name"] == "kitchen" and meta["description"] == "ground floor"
        assert [s.name for s in store.list_spaces()] == ["attic", "kitchen"]
        assert store.get_space("kitchen") == kitchen

    def test_names_are_case_insensitive(self, store):
        store.create_space("Kitchen")
        assert store.get_space("kitchen").name == "Kitchen"
        with pytest.raises(Conflict, match="already exists"):
            store.create_space("KITCHEN")

    def test_duplicate(self, store):
        store.create_space("kitchen")
        with pytest.raises(Conflict, match="'kitchen' already exists"):
            store.create_space("kitchen")

    def test_foreign_folder_in_the_way(self, store, data_dir):
        (data_dir / "photos").mkdir()
        (data_dir / "photos" / "a.jpg").write_bytes(b"x")
        with pytest.raises(Conflict, match="not an insitu space"):
            store.create_space("photos")
        assert (data_dir / "photos" / "a.jpg").exists()

    def test_not_found_names_the_others(self, store):
        store.create_space("kitchen")
        store.create_space("office")
        with pytest.raises(NotFound, match=r"'garage'.*kitchen, office"):
            store.get_space("garage")

    def test_not_found_suggests_the_closest(self, store):
        store.create_space("kitchen")
        store.create_space("office")
        with pytest.raises(NotFound, match=r"'Kitchn'.*; did you mean 'kitchen'\?"):
            store.get_space("Kitchn")
        with pytest.raises(NotFound) as err:
            store.get_space("garage")
        assert "did you mean" not in str(err.value)  # nothing close: no guess

    def test_delete_if_idle_refuses_while_a_job_runs(self, store, data_dir):
        store.create_space("kitchen")
        job = store.create_job("process", "kitchen")
        with pytest.raises(Conflict, match=f"unfinished jobs \\({job.id}\\)"):
            store.delete_space("kitchen", if_idle=True)
        assert (data_dir / "kitchen").is_dir()
        store.update_job(job.id, state="done")
        store.delete_space("kitchen", if_idle=True)
        assert store.list_spaces() == []

    def test_delete(self, store, data_dir):
        store.create_space("kitchen")
        write_version(store, "kitchen")
        store.create_space("office")
        store.delete_space("kitchen")
        assert [s.name for s in store.list_spaces()] == ["office"]
        assert not (data_dir / "kitchen").exists()
        assert list((data_dir / ".insitu" / "trash").iterdir()) == []
        with pytest.raises(NotFound):
            store.delete_space("kitchen")
        store.create_space("kitchen")  # the name is free again
        assert store.get_space("kitchen").n_versions == 0

    def test_persists_across_opens(self, data_dir):
        with Store(data_dir) as s:
            s.create_space("kitchen", description="d")
            write_version(s, "kitchen")
        with Store(data_dir) as s:
            space = s.get_space("kitchen")
            assert (space.description, space.n_versions) == ("d", 1)

    def test_data_dir_is_a_file(self, tmp_path):
        (tmp_path / "f").write_text("x")
        with pytest.raises(ConfigError, match="not a folder"):
            Store(tmp_path / "f")

    def test_closed_store(self, data_dir):
        s = Store(data_dir)
        s.close()
        s.close()
        with pytest.raises(InsituError, match="closed"):
            s.list_spaces()
