"""What a live session keeps on disk for a restarted server: its record round-trips, its
journal replays up to the first line a crash tore (or a frame file that is missing), and a
folder whose record is unreadable is left alone, named in a warning."""

from __future__ import annotations

import logging

from insitu.fusion import FusionConfig
from insitu.live.protocol import LiveSetup
from insitu.live.record import (
    JournalEntry,
    SessionRecord,
    append_journal,
    frame_path,
    read_journal,
    recorded_sessions,
    write_record,
)


def _record(folder, session_id: str = "a" * 32) -> SessionRecord:
    record = SessionRecord(
        id=session_id,
        space="Kitchen",
        setup=LiveSetup(
            pose_convention="opengl", K_depth=(500.0, 500.0, 80.0, 60.0), keep_volume=True
        ),
        fusion=FusionConfig(voxel_size_m=0.05, depth_max_m=3.0),
        encoder="bridge:lite0",
        vocabulary_file=None,
        spec="bridge:lite0",
        weights="0" * 64,
    )
    (folder / session_id / "frames").mkdir(parents=True)
    write_record(folder / session_id, record)
    return record


def test_a_record_reads_back_as_written(tmp_path):
    record = _record(tmp_path)
    assert recorded_sessions(tmp_path) == [record]


def test_the_journal_replays_up_to_a_torn_line_or_a_missing_frame(tmp_path):
    folder = tmp_path / _record(tmp_path).id
    for i in (4, 2, 7):
        frame_path(folder, i).write_bytes(b"frame")
        append_journal(folder, JournalEntry(i, i == 4, 3))
    assert read_journal(folder) == [
        JournalEntry(4, True, 3),
        JournalEntry(2, False, 3),
        JournalEntry(7, False, 3),
    ]
    append_journal(folder, JournalEntry(9, True, 3))  # its frame file is not there
    frame_path(folder, 10).write_bytes(b"frame")
    append_journal(folder, JournalEntry(10, True, 3))
    assert [e.index for e in read_journal(folder)] == [4, 2, 7]
    frame_path(folder, 9).write_bytes(b"frame")
    with open(folder / "fused.jsonl", "a") as f:
        f.write('{"index": 11, "fea')  # torn by the crash
    assert [e.index for e in read_journal(folder)] == [4, 2, 7, 9, 10]


def test_an_unreadable_record_is_left_alone_and_named(tmp_path, caplog):
    good = _record(tmp_path)
    bad = tmp_path / ("b" * 32)
    (bad / "frames").mkdir(parents=True)
    (bad / "session.json").write_text('{"protocol": "insitu-live/1", "id": "x"}')
    with caplog.at_level(logging.WARNING, logger="insitu.live"):
        assert recorded_sessions(tmp_path) == [good]
    assert str(bad / "session.json") in caplog.text and "not a live session record" in caplog.text
    assert (bad / "session.json").exists()
