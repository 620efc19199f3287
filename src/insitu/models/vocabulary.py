"""Class vocabularies for semantics: names, and which are "stuff" (amorphous background).

The default is the 133 COCO-panoptic classes (``coco_panoptic.txt`` beside this file). A
vocabulary file has one class per line; ``[stuff]`` after a name marks background classes
(wall, floor, ceiling, ...); ``#`` starts a comment; blank lines are ignored::

    chair
    coffee machine
    wall [stuff]
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path

from insitu.errors import ConfigError, NotFound

_STUFF_MARK = "[stuff]"


@dataclass(frozen=True)
class Vocabulary:
    """An ordered list of class names; class index i is ``names[i]``.

    Attributes:
        names: unique, non-empty class names (what prompts and object keys use).
        stuff: per name, True for amorphous background (wall, floor, sky).
    """

    names: tuple[str, ...]
    stuff: tuple[bool, ...]

    def __post_init__(self) -> None:
        if len(self.names) != len(self.stuff):
            raise ConfigError(
                f"vocabulary: {len(self.names)} names but {len(self.stuff)} stuff flags"
            )
        if not self.names:
            raise ConfigError("vocabulary: no classes")
        seen: set[str] = set()
        for n in self.names:
            if not n.strip() or n != n.strip():
                raise ConfigError(f"vocabulary: invalid class name {n!r}")
            if n in seen:
                raise ConfigError(f"vocabulary: duplicate class name {n!r}")
            if "/" in n:
                # Object keys are "<class>:<n>" and appear as one URL path segment.
                raise ConfigError(f"vocabulary: class name {n!r} contains '/' (use another word)")
            seen.add(n)

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise NotFound(f"class {name!r} is not in the vocabulary") from None

    @property
    def things(self) -> tuple[str, ...]:
        return tuple(n for n, s in zip(self.names, self.stuff, strict=True) if not s)

    @property
    def stuff_names(self) -> tuple[str, ...]:
        return tuple(n for n, s in zip(self.names, self.stuff, strict=True) if s)

    @staticmethod
    def parse(text: str, where: str = "vocabulary") -> Vocabulary:
        """Read the file format described in the module docstring."""
        names: list[str] = []
        stuff: list[bool] = []
        for lineno, raw in enumerate(text.splitlines(), 1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            is_stuff = line.endswith(_STUFF_MARK)
            name = line.removesuffix(_STUFF_MARK).strip() if is_stuff else line
            if not name or "[" in name:
                raise ConfigError(f"{where}:{lineno}: cannot read class from {raw!r}")
            if name in names:
                raise ConfigError(f"{where}:{lineno}: duplicate class {name!r}")
            names.append(name)
            stuff.append(is_stuff)
        if not names:
            raise ConfigError(f"{where}: no classes")
        return Vocabulary(tuple(names), tuple(stuff))

    @staticmethod
    def from_file(path: str | Path) -> Vocabulary:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise NotFound(f"{path}: cannot read vocabulary: {exc.strerror or exc}") from None
        return Vocabulary.parse(text, str(path))

    @staticmethod
    def from_names(
        names: list[str] | tuple[str, ...], *, stuff: tuple[str, ...] = ()
    ) -> Vocabulary:
        return Vocabulary(tuple(names), tuple(n in stuff for n in names))

    def extend(self, names: list[str] | tuple[str, ...], *, stuff: bool = False) -> Vocabulary:
        """A vocabulary with ``names`` appended (names already present are skipped)."""
        new = [n.strip() for n in names if n.strip() and n.strip() not in self.names]
        new = list(dict.fromkeys(new))
        return Vocabulary(self.names + tuple(new), self.stuff + (stuff,) * len(new))

    def to_text(self) -> str:
        return "".join(
            f"{n} {_STUFF_MARK}\n" if s else f"{n}\n"
            for n, s in zip(self.names, self.stuff, strict=True)
        )


@cache
def coco_panoptic() -> Vocabulary:
    """The 133 COCO-panoptic classes in the dataset's order (its 80 things, then its 53 stuff
    classes), with the ten stuff classes that are furniture (table, cabinet, shelf, ...)
    counted as things: 90 things, 43 stuff."""
    text = resources.files("insitu.models").joinpath("coco_panoptic.txt").read_text("utf-8")
    return Vocabulary.parse(text, "coco_panoptic.txt")
