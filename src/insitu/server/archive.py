"""Safe extraction of uploaded capture archives (zip, tar, tar.gz / .bz2 / .xz).

Refused, with :class:`BadArchive` naming the member: absolute paths, drive letters, ``..``
components, names over 255 bytes or paths over 1024 bytes or 32 folders deep, symbolic and
hard links, devices and other special files, more than
``max_members`` entries, and zip bombs: a total extracted size over ``max_bytes`` or over
``max_ratio`` times the archive's size. Sizes are counted while writing, so an archive that
lies about its members' sizes is stopped as well. Nothing is extracted outside ``dest``.
"""

from __future__ import annotations

import errno
import lzma
import shutil
import stat
import tarfile
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO

from insitu.server.errors import BadArchive

_CHUNK = 1 << 20
_CLASHES = (FileExistsError, IsADirectoryError, NotADirectoryError)
_IGNORED = ("__MACOSX", ".DS_Store")
MAX_NAME_BYTES = 255
"""Longest file or folder name (every common file system's limit)."""
MAX_PATH_BYTES = 1024
"""Longest member path: with the server's upload folder in front it stays far below the
system's 4096 (captures need a few folders of short names)."""
MAX_DEPTH = 32
"""Most folders a member path may have."""


@dataclass(frozen=True)
class ArchiveLimits:
    max_bytes: int = 16 << 30
    """Total extracted bytes."""
    max_ratio: float = 200.0
    """Extracted bytes / archive bytes."""
    max_members: int = 200_000
    """Entries (files and folders)."""


def archive_kind(path: Path) -> str:
    """``"zip"`` or ``"tar"`` (possibly compressed) by the file's first bytes."""
    with open(path, "rb") as f:
        head = f.read(512)
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06"):
        return "zip"
    if head[:2] == b"\x1f\x8b" or head[:3] == b"BZh" or head[:6] == b"\xfd7zXZ\x00":
        return "tar"
    if len(head) >= 262 and head[257:262] == b"ustar":
        return "tar"
    if not head:
        raise BadArchive("the upload is empty (expected a zip or tar archive of a capture)")
    raise BadArchive("the upload is not a zip or tar archive (tar.gz, tar.bz2, tar.xz also work)")


def safe_member_path(name: str) -> PurePosixPath | None:
    """The relative path a member may be extracted to, ``None`` for entries to skip.

    Raises:
        BadArchive: an absolute path, a drive letter, or a ``..`` component.
    """
    norm = name.replace("\\", "/")
    if norm.startswith("/") or (len(norm) > 1 and norm[1] == ":"):
        raise BadArchive(f"archive member {_short(name)!r} has an absolute path")
    parts = [p for p in norm.split("/") if p not in ("", ".")]
    if any(p == ".." for p in parts):
        raise BadArchive(f"archive member {_short(name)!r} points outside the archive ('..')")
    if any("\x00" in p for p in parts):
        raise BadArchive(f"archive member {_short(name)!r} has a NUL in its name")
    long = next(
        (p for p in parts if len(p.encode("utf-8", "surrogateescape")) > MAX_NAME_BYTES), None
    )
    if long is not None:
        raise BadArchive(
            f"archive member {_short(name)!r}: the name {_short(long)!r} is longer than "
            f"{MAX_NAME_BYTES} bytes"
        )
    if len(norm.encode("utf-8", "surrogateescape")) > MAX_PATH_BYTES or len(parts) > MAX_DEPTH:
        raise BadArchive(
            f"archive member {_short(name)!r}: its path is longer than {MAX_PATH_BYTES} bytes "
            f"or deeper than {MAX_DEPTH} folders"
        )
    if not parts or parts[0] in _IGNORED or parts[-1] in _IGNORED:
        return None
    return PurePosixPath(*parts)


def _short(name: str, limit: int = 80) -> str:
    """A member name cut for messages (names can be kilobytes long)."""
    return name if len(name) <= limit else f"{name[: limit // 2]}...{name[-limit // 4 :]}"


class _Budget:
    def __init__(self, limits: ArchiveLimits, archive_bytes: int) -> None:
        self.limit = min(limits.max_bytes, int(limits.max_ratio * max(archive_bytes, 1024)))
        self.ratio_bound = self.limit < limits.max_bytes
        self.limits = limits
        self.used = 0
        self.members = 0

    def member(self, name: str) -> None:
        self.members += 1
        if self.members > self.limits.max_members:
            raise BadArchive(f"the archive has more than {self.limits.max_members} entries")

    def spend(self, n: int, name: str) -> None:
        self.used += n
        if self.used > self.limit:
            why = (
                f"more than {self.limits.max_ratio:g} times the archive's size (a zip bomb?)"
                if self.ratio_bound
                else f"more than the limit of {self.limits.max_bytes} bytes"
            )
            raise BadArchive(f"extracting {_short(name)!r}: the archive expands to {why}")


def _copy(src: IO[bytes], dst: Path, budget: _Budget, name: str) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(dst, "xb") as out:
        while chunk := src.read(_CHUNK):
            budget.spend(len(chunk), name)
            out.write(chunk)


def _zip_members(zf: zipfile.ZipFile, budget: _Budget) -> Iterator[tuple[zipfile.ZipInfo, Path]]:
    infos = zf.infolist()
    if len(infos) > budget.limits.max_members:
        raise BadArchive(f"the archive has more than {budget.limits.max_members} entries")
    declared = 0
    for info in infos:  # the member that takes the declared total over the limit is named
        declared += info.file_size
        if declared > budget.limit:
            budget.spend(declared, info.filename)  # raises with the reason
    for info in infos:
        rel = safe_member_path(info.filename)
        kind = stat.S_IFMT(info.external_attr >> 16)  # 0: no Unix file type recorded
        if kind == stat.S_IFLNK:
            raise BadArchive(f"archive member {_short(info.filename)!r} is a symbolic link")
        if kind not in (0, stat.S_IFREG, stat.S_IFDIR):
            raise BadArchive(f"archive member {_short(info.filename)!r} is not a regular file")
        budget.member(info.filename)
        if rel is not None:
            yield info, Path(*rel.parts)


def _extract_zip(path: Path, dest: Path, budget: _Budget) -> None:
    try:
        with zipfile.ZipFile(path) as zf:
            for info, rel in list(_zip_members(zf, budget)):
                if info.is_dir():
                    (dest / rel).mkdir(parents=True, exist_ok=True)
                    continue
                with zf.open(info) as src:
                    _copy(src, dest / rel, budget, info.filename)
    except (
        zipfile.BadZipFile,
        zipfile.LargeZipFile,
        EOFError,
        NotImplementedError,
        zlib.error,
        lzma.LZMAError,
    ) as exc:
        raise BadArchive(f"corrupt or unsupported zip archive ({exc})") from None
    except RuntimeError as exc:  # encrypted members
        raise BadArchive(f"cannot read the zip archive ({exc})") from None


def _extract_tar(path: Path, dest: Path, budget: _Budget) -> None:
    try:
        with tarfile.open(path, mode="r:*") as tf:
            for member in tf:  # streamed: a bomb is stopped before it is all decompressed
                rel = safe_member_path(member.name)
                if member.issym() or member.islnk():
                    raise BadArchive(f"archive member {_short(member.name)!r} is a link")
                if not (member.isfile() or member.isdir()):
                    raise BadArchive(
                        f"archive member {_short(member.name)!r} is not a regular file"
                    )
                budget.member(member.name)
                if rel is None:
                    continue
                target = dest / Path(*rel.parts)
                if member.isdir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                if budget.used + member.size > budget.limit:
                    budget.spend(member.size, member.name)  # raises with the reason
                src = tf.extractfile(member)
                if src is None:
                    raise BadArchive(f"archive member {_short(member.name)!r} cannot be read")
                with src:
                    _copy(src, target, budget, member.name)
    except _CLASHES:
        raise
    except (tarfile.TarError, EOFError, zlib.error, lzma.LZMAError, ValueError) as exc:
        raise BadArchive(f"corrupt or unsupported tar archive ({exc})") from None
    except OSError as exc:
        if exc.errno is None:  # BadGzipFile, bz2's "invalid data stream": not disk errors
            raise BadArchive(f"corrupt or unsupported tar archive ({exc})") from None
        raise


def extract_archive(path: Path, dest: Path, limits: ArchiveLimits | None = None) -> str:
    """Extract the zip or tar ``path`` into the (new, empty) folder ``dest``.

    Returns:
        The kind, ``"zip"`` or ``"tar"``.

    Raises:
        BadArchive: see the module docstring; ``dest`` is removed then.
    """
    limits = limits or ArchiveLimits()
    kind = archive_kind(path)
    budget = _Budget(limits, path.stat().st_size)
    dest.mkdir(parents=True)
    try:
        if kind == "zip":
            _extract_zip(path, dest, budget)
        else:
            _extract_tar(path, dest, budget)
    except _CLASHES as exc:
        shutil.rmtree(dest, ignore_errors=True)
        where = Path(exc.filename).relative_to(dest) if exc.filename else "an entry"
        raise BadArchive(f"the archive holds {str(where)!r} twice, or as file and folder") from None
    except OSError as exc:
        shutil.rmtree(dest, ignore_errors=True)
        if exc.errno in (errno.ENAMETOOLONG, errno.ELOOP, errno.EILSEQ, errno.EINVAL):
            raise BadArchive(
                f"the archive holds a member the file system refuses ({exc.strerror})"
            ) from None
        raise
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    return kind


def capture_root(folder: Path) -> Path:
    """The folder inside an extracted archive that holds the capture: descend while the only
    entry is one folder (archives usually wrap the capture in a folder of its name)."""
    root = folder
    while True:
        entries = [e for e in root.iterdir() if e.name not in _IGNORED]
        if len(entries) == 1 and entries[0].is_dir() and not entries[0].is_symlink():
            root = entries[0]
            continue
        return root
