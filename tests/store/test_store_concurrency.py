"""Several writers on one space: threads sharing a store, separate stores, separate processes."""

from __future__ import annotations

import threading

import pytest
from store_helpers import spawn_child, write_version

from insitu.store import Store

PER_WRITER = 8
TAGS = ("p0", "p1", "p2")

# Child: wait for the start file, then store PER_WRITER versions tagged with its name.
WRITER = """
import os, sys, time
from insitu.store import Store
data, tag, go, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
store = Store(data)
while not os.path.exists(go):
    time.sleep(0.002)
for i in range(n):
    with store.new_version("kitchen", capture_name=f"{tag}-{i}") as draft:
        (draft.path / "payload.bin").write_bytes(tag.encode() * 1000)
        draft.manifest = {"writer": tag}
print("ok", flush=True)
"""


def _check_versions(store: Store, tags: list[str]) -> None:
    versions = store.list_versions("kitchen")
    assert [v.index for v in versions] == list(range(len(tags) * PER_WRITER))
    for tag in tags:
        mine = [v for v in versions if v.capture_name.startswith(f"{tag}-")]
        # each writer's versions are numbered in the order it wrote them
        assert [v.capture_name for v in mine] == [f"{tag}-{i}" for i in range(PER_WRITER)]
        assert all(v.manifest.get("writer", tag) == tag for v in mine)
    assert not list((store.data_dir / "kitchen" / ".staging").iterdir())


def _run_threads(target, n: int) -> None:
    errors: list[BaseException] = []
    barrier = threading.Barrier(n)

    def run(i: int) -> None:
        try:
            barrier.wait()
            target(i)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors, errors


@pytest.fixture
def kitchen(store):
    store.create_space("kitchen")
    return store


def test_threads_sharing_one_store(kitchen):
    def work(i: int) -> None:
        for k in range(PER_WRITER):
            write_version(kitchen, "kitchen", capture_name=f"t{i}-{k}")
            kitchen.add_label("kitchen", "latest", "note", {"thread": i})

    _run_threads(work, 3)
    _check_versions(kitchen, ["t0", "t1", "t2"])
    assert len(kitchen.list_labels("kitchen")) == 3 * PER_WRITER


def test_two_stores_in_two_threads(kitchen, data_dir):
    stores = [Store(data_dir), Store(data_dir)]
    try:
        _run_threads(
            lambda i: [
                write_version(stores[i], "kitchen", capture_name=f"s{i}-{k}")
                for k in range(PER_WRITER)
            ],
            2,
        )
    finally:
        for s in stores:
            s.close()
    _check_versions(kitchen, ["s0", "s1"])


def test_several_processes(kitchen, data_dir, tmp_path):
    go = tmp_path / "go"
    children = [spawn_child(WRITER, str(data_dir), tag, str(go), str(PER_WRITER)) for tag in TAGS]
    try:
        write_version(kitchen, "kitchen", capture_name="parent-0")  # the parent writes too
        go.touch()
        for child in children:
            out, err = child.communicate(timeout=60)
            assert child.returncode == 0 and out.strip() == "ok", err
    finally:
        for child in children:
            child.kill()
            child.wait()
    versions = kitchen.list_versions("kitchen")
    assert [v.index for v in versions] == list(range(1 + len(TAGS) * PER_WRITER))
    assert versions[0].capture_name == "parent-0"
    for tag in TAGS:
        mine = [v.capture_name for v in versions if v.capture_name.startswith(tag)]
        assert mine == [f"{tag}-{i}" for i in range(PER_WRITER)]
        for v in versions:
            if v.capture_name.startswith(tag):
                assert (v.path / "payload.bin").read_bytes() == tag.encode() * 1000
