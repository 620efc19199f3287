"""What a live session keeps on disk while it runs, so that a server that crashed (or was
killed) finds its unfinished sessions when it starts again and rebuilds them.

A session's folder holds

- ``session.json``: its id, space, the device's setup, the fusion settings and the encoder,
  written once when it opens;
- ``frames/NNNNNNNNNNNN.bin``: every fused frame, as the device sent it (the protocol's own
  binary message: JPEG or PNG colour, PNG or raw depth; the same reader decodes it again);
- ``fused.jsonl``: one line per fused frame, in the order they were fused, appended after the
  frame's file is complete: its index and whether its features were fused.

Replaying the journal's frames in its order, with the features it says, integrates exactly
what the session had integrated (fusion is deterministic), so the rebuilt volume, and the
version it closes into, is the one the crashed server would have made. A journal line torn
by the crash, or naming a frame file that is missing, ends the replay there: what follows was
never acknowledged to the device as fused, and it may send those frames again.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path

from insitu.errors import CaptureError
from insitu.fusion import FusionConfig
from insitu.live.protocol import PROTOCOL, LiveSetup

log = logging.getLogger("insitu.live")

RECORD_FILE = "session.json"
JOURNAL_FILE = "fused.jsonl"
FRAMES_DIR = "frames"


@dataclass(frozen=True)
class SessionRecord:
    """What ``session.json`` says of a session: enough to open it again, the same way."""

    id: str
    space: str
    setup: LiveSetup
    fusion: FusionConfig
    encoder: str
    """The encoder spec the session fuses with (the space's own, or the server's)."""
    vocabulary_file: str | None
    spec: str | None = None
    """The full encoder spec the version's manifest records (None: a test's encoder)."""
    weights: str | None = None

    def to_json(self) -> dict:
        return {
            "protocol": PROTOCOL,
            "id": self.id,
            "space": self.space,
            "setup": self.setup.to_message(),
            "fusion": dataclasses.asdict(self.fusion),
            "encoder": self.encoder,
            "vocabulary_file": self.vocabulary_file,
            "spec": self.spec,
            "weights": self.weights,
        }

    @classmethod
    def from_json(cls, data: dict, where: str) -> SessionRecord:
        """Raises CaptureError naming ``where`` and the field when the record is not one."""
        try:
            if data.get("protocol") != PROTOCOL:
                raise CaptureError(f"protocol {data.get('protocol')!r} is not {PROTOCOL!r}")
            return cls(
                id=str(data["id"]),
                space=str(data["space"]),
                setup=LiveSetup.from_message(data["setup"]),
                fusion=FusionConfig(**data["fusion"]),
                encoder=str(data["encoder"]),
                vocabulary_file=data.get("vocabulary_file"),
                spec=data.get("spec"),
                weights=data.get("weights"),
            )
        except (KeyError, TypeError, ValueError, AttributeError, CaptureError) as exc:
            raise CaptureError(f"{where}: not a live session record ({exc})") from None


@dataclass(frozen=True)
class JournalEntry:
    index: int
    features: bool
    stride: int
    """The feature stride the session had chosen when it fused the frame."""


def write_record(folder: Path, record: SessionRecord) -> None:
    tmp = folder / (RECORD_FILE + ".tmp")
    tmp.write_text(json.dumps(record.to_json(), indent=1))
    tmp.replace(folder / RECORD_FILE)


def frame_path(folder: Path, index: int) -> Path:
    return folder / FRAMES_DIR / f"{index:012d}.bin"


def append_journal(folder: Path, entry: JournalEntry) -> None:
    """One line, written after the frame's file (a crash between the two loses the frame,
    never names a frame that is not there)."""
    line = json.dumps({"index": entry.index, "features": entry.features, "stride": entry.stride})
    with open(folder / JOURNAL_FILE, "a") as f:
        f.write(line + "\n")


def read_journal(folder: Path) -> list[JournalEntry]:
    """The frames fused, in order, up to the first line that is torn or names a missing
    frame file (see the module's docstring)."""
    path = folder / JOURNAL_FILE
    if not path.is_file():
        return []
    out: list[JournalEntry] = []
    seen: set[int] = set()
    for n, line in enumerate(path.read_text().splitlines(), 1):
        try:
            d = json.loads(line)
            entry = JournalEntry(int(d["index"]), bool(d["features"]), max(1, int(d["stride"])))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            log.warning("live: %s line %d is torn; the replay stops before it", path, n)
            break
        if not frame_path(folder, entry.index).is_file():
            log.warning("live: %s line %d names a missing frame; the replay stops", path, n)
            break
        if entry.index not in seen:
            seen.add(entry.index)
            out.append(entry)
    return out


def recorded_sessions(root: Path) -> list[SessionRecord]:
    """The sessions recorded under ``root`` (the server's live folder), oldest first. A
    folder whose record cannot be read is left as it is, with a warning naming it."""
    if not root.is_dir():
        return []
    out = []
    folders = sorted((p for p in root.iterdir() if p.is_dir()), key=lambda p: p.stat().st_mtime_ns)
    for folder in folders:
        path = folder / RECORD_FILE
        if not path.is_file():
            log.warning("live: %s has no %s; left as it is", folder, RECORD_FILE)
            continue
        try:
            record = SessionRecord.from_json(json.loads(path.read_text()), str(path))
        except (CaptureError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            log.warning("live: %s; left as it is", exc)
            continue
        if record.id != folder.name:
            log.warning("live: %s names session %s; left as it is", path, record.id)
            continue
        out.append(record)
    return out
