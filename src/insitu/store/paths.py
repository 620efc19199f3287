"""Where things live: the data directory, space and version names, the on-disk layout."""

from __future__ import annotations

import os
import re
from pathlib import Path

import platformdirs

from insitu.errors import ConfigError

DATA_ENV = "INSITU_DATA"
"""Environment variable naming the data directory when no ``--data DIR`` is given."""

DB_NAME = "insitu.sqlite"
INTERNAL = ".insitu"
"""Hidden folder of the data directory: ``locks/``, ``owners/``, ``trash/``."""
STAGING = ".staging"
"""Hidden folder of a space where unfinished versions are written."""
SPACE_FILE = "space.json"
MANIFEST = "manifest.json"
OBJECTS = "objects.json"

_SPACE_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
_VERSION_RE = re.compile(r"^v(\d{3,})$")


def resolve_data_dir(data_dir: str | os.PathLike[str] | None = None) -> Path:
    """The data directory: ``data_dir`` if given, else ``$INSITU_DATA``, else the platform's
    user data folder (``platformdirs.user_data_dir("insitu")``). Empty strings count as not
    given.

    Nothing is created; :class:`~insitu.store.Store` creates the folder when it opens it.

    Args:
        data_dir: an explicit folder (``--data DIR``); ``~`` is expanded.

    Returns:
        An absolute path.

    Example:
        >>> resolve_data_dir("/tmp/twins")
        PosixPath('/tmp/twins')
    """
    if data_dir is not None and str(data_dir) != "":
        chosen = Path(data_dir)
    elif os.environ.get(DATA_ENV):
        chosen = Path(os.environ[DATA_ENV])
    else:
        chosen = Path(platformdirs.user_data_dir("insitu", appauthor=False))
    return chosen.expanduser().absolute()


def check_space_name(name: object) -> str:
    """Return ``name`` if it is a valid space name, else raise :class:`ConfigError`.

    A name is 1-64 characters of letters, digits, ``.``, ``_`` and ``-``, starts with a letter
    or digit and contains no ``..``. Names are unique regardless of case (``Kitchen`` and
    ``kitchen`` are the same space) so that data directories work on case-insensitive disks.
    """
    if not isinstance(name, str):
        raise ConfigError(f"space name must be a string, got {type(name).__name__}")
    if not _SPACE_RE.fullmatch(name):
        raise ConfigError(
            f"invalid space name {name!r}: use 1-64 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit"
        )
    if ".." in name:
        raise ConfigError(f"invalid space name {name!r}: it must not contain '..'")
    if name.lower().startswith(DB_NAME):
        raise ConfigError(f"invalid space name {name!r}: it clashes with the index file {DB_NAME}")
    return name


def version_name(index: int) -> str:
    """``3 -> "v003"``; numbers past 999 simply get more digits (``"v1000"``)."""
    return f"v{index:03d}"


def parse_version_name(name: str) -> int | None:
    """``"v003" -> 3``; ``None`` for anything that is not a canonical version folder name."""
    m = _VERSION_RE.fullmatch(name)
    if m is None:
        return None
    index = int(m.group(1))
    return index if version_name(index) == name else None


def version_folders(space_dir: Path) -> dict[int, Path]:
    """The ``vNNN`` folders present in a space folder, by index."""
    found: dict[int, Path] = {}
    try:
        entries = list(os.scandir(space_dir))
    except FileNotFoundError:
        return found
    for entry in entries:
        index = parse_version_name(entry.name)
        if index is not None and entry.is_dir(follow_symlinks=False):
            found[index] = Path(entry.path)
    return found
