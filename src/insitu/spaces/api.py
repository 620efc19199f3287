"""The Python API: a handle on one space for notebooks and scripts.

    >>> import insitu
    >>> space = insitu.open_space("kitchen")
    >>> space.search("a mug").objects[0].label
    >>> space.rename("chair:0", "Joe's chair")
    >>> space.learn(); run = space.diff("v000", "v001"); run.diff.by_state("moved")

Every method is the operation the CLI and the server run (:mod:`insitu.spaces`), on the
store the CLI uses (``$INSITU_DATA`` or the user data folder, or ``data``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from insitu.errors import NotFound
from insitu.store import Label, Store, Version


def open_space(name: str, data: str | Path | None = None, *, create: bool = False) -> Space:
    """The space ``name`` of the store at ``data`` (default: the CLI's).

    Raises:
        NotFound: no such space (the message names the spaces there are) and not ``create``.
    """
    store = Store(data)
    try:
        sp = store.get_space(name)
    except NotFound:
        if not create:
            raise
        sp = store.create_space(name)
    return Space(store, sp.name)


@dataclass
class Space:
    """One space of a store; ``version`` arguments take ``vNNN``, an index or ``latest``."""

    store: Store
    name: str

    def __repr__(self) -> str:
        return f"Space({self.name!r}, versions={[v.name for v in self.versions()]})"

    # -- versions ------------------------------------------------------------------------------

    def versions(self) -> list[Version]:
        return self.store.list_versions(self.name)

    def version(self, version: str | int = "latest") -> Version:
        return self.store.get_version(self.name, version)

    def process(self, capture: str | Path, options=None, **kwargs) -> Version:
        """A capture into the next version (:func:`insitu.spaces.process_capture`)."""
        from insitu.spaces.process import process_capture

        return process_capture(self.store, self.name, capture, options, **kwargs)

    def scene(self, version: str | int = "latest", *, as_made: bool = False):
        """The version's scene with the user's merges and names applied (``as_made``: as the
        pipeline made it)."""
        from insitu.spaces.process import open_scene, user_scene

        if as_made:
            return open_scene(self.store, self.name, version)[1]
        return user_scene(self.store, self.name, version)[1]

    def export(self, out: str | Path, version: str | int = "latest", **kwargs) -> list[Path]:
        """Mesh, objects and (``points=True``) surface points for other tools."""
        from insitu.spaces.process import export_version

        return export_version(self.store, self.name, out, version, **kwargs)[2]

    # -- objects and the user's actions --------------------------------------------------------

    def objects(self, version: str | int = "latest", *, include_merged: bool = False) -> list[dict]:
        """The version's objects as the user sees them: records with ``name``,
        ``remembered``, ``merged_into`` and ``members``."""
        from insitu.spaces.labels import current_objects

        objects = current_objects(self.store, self.name, self.version(version).name).values()
        return [o for o in objects if include_merged or o["merged_into"] is None]

    def labels(self, version: str | int = "latest", *, include_undone: bool = False) -> list[Label]:
        return self.store.list_labels(
            self.name, self.version(version).name, include_undone=include_undone
        )

    def _act(self, version, action: str, payload: dict[str, Any]) -> Label:
        from insitu.spaces.labels import act

        return act(self.store, self.name, self.version(version).name, action, payload)

    def rename(self, key: str, name: str | None, *, version: str | int = "latest") -> Label:
        return self._act(version, "rename", {"key": key, "name": name})

    def remember(self, *keys: str, label: str | None = None, version="latest") -> Label:
        payload = {"key": keys[0], "label": label} if len(keys) == 1 else {"keys": list(keys)}
        return self._act(version, "remember", payload)

    def forget(self, key: str, *, version: str | int = "latest") -> Label:
        return self._act(version, "forget", {"key": key})

    def merge(self, *keys: str, name: str | None = None, version="latest") -> Label:
        return self._act(version, "merge", {"keys": list(keys), "name": name})

    def undo(self, label_id: int | None = None, *, version: str | int = "latest") -> Label:
        """Undo an action (default: the version's last one)."""
        from insitu.spaces.labels import undo

        return undo(self.store, self.name, self.version(version).name, label_id)

    # -- search, learning, diff ----------------------------------------------------------------

    def search(self, text: str, version: str | int = "latest", *, top_k: int = 10, **config):
        """Ranked objects (with the user's names; an object named in the text comes first)
        and the per-vertex relevance (:class:`insitu.query.QueryResult`)."""
        from insitu.query import QueryConfig
        from insitu.spaces.named_search import search

        cfg = QueryConfig(top_k=top_k, **config)
        return search(self.store, self.name, text, version=version, config=cfg)[2]

    def learn(self, versions: list[str] | None = None, *, fresh: bool = False, config=None):
        """Train (or fine-tune) the in-situ model on the remembered objects."""
        from insitu.spaces.learning import learn_space

        return learn_space(self.store, self.name, versions, fresh=fresh, config=config)

    def model(self) -> dict[str, Any]:
        """The in-situ model's status (``trained``, ``trained_at``, classes, ...)."""
        from insitu.spaces.learning import model_status

        return model_status(self.store, self.name)

    def diff(self, base: str, version: str = "latest", *, carry_over: bool = False):
        """What changed from ``base`` to ``version`` (a :class:`insitu.spaces.DiffRun`);
        with ``carry_over``, the objects found keep their names and labels from ``base``."""
        from insitu.spaces.learning import carry_over as carry
        from insitu.spaces.learning import diff_space

        run = diff_space(self.store, self.name, base, version)
        if carry_over:
            carry(self.store, run)
        return run
