"""Frames decoded ahead on a thread of their own: the same frames in the same order, errors
where they happened, nothing left running, and the same fused volume."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from insitu.capture import CaptureOptions, open_capture
from insitu.capture.prefetch import PREFETCH_NICE, prefetched
from insitu.fusion import FusionConfig
from insitu.fusion.pipeline import fuse_frames


def test_items_come_in_order_from_another_thread():
    producers = []

    def items():
        for i in range(20):
            producers.append(threading.get_ident())
            yield i

    assert list(prefetched(items(), depth=2)) == list(range(20))
    assert set(producers) == {producers[0]} and producers[0] != threading.get_ident()


def test_reading_runs_ahead_while_the_caller_works():
    read = []

    def items():
        for i in range(4):
            read.append(i)
            yield i

    it = prefetched(items(), depth=2)
    assert next(it) == 0
    # While the caller works on item 0, items 1 and 2 wait in the queue and 3 is read and
    # waits to go in; the reader goes no further.
    deadline = time.monotonic() + 10
    while len(read) < 4 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert read == [0, 1, 2, 3]
    assert list(it) == [1, 2, 3]


def test_an_error_is_raised_after_the_items_before_it():
    def items():
        yield "a"
        yield "b"
        raise ValueError("frame-000002.depth.png: truncated file")

    got = []
    with pytest.raises(ValueError, match="frame-000002"):
        for x in prefetched(items()):
            got.append(x)
    assert got == ["a", "b"]


def test_something_that_is_not_iterable_fails_in_the_caller():
    with pytest.raises(TypeError):
        list(prefetched(42))


def test_stopping_early_stops_the_reader_and_closes_the_source():
    closed = threading.Event()
    read = []

    def items():  # a capture of many frames
        try:
            for i in range(1000):
                read.append(i)
                yield i
        finally:
            closed.set()

    before = threading.active_count()
    for x in prefetched(items(), depth=2):
        if x == 3:
            break
    assert closed.wait(10)
    assert len(read) <= 3 + 1 + 2 + 1  # what was consumed, queued and being read at most
    assert threading.active_count() == before


def test_fusing_with_frames_read_ahead_gives_the_same_volume(redkitchen):
    def fused(depth: int):
        frames = open_capture(redkitchen, CaptureOptions(max_frames=6, stride=10))
        vol, t = fuse_frames(
            frames, FusionConfig(voxel_size_m=0.08), progress=False, prefetch=depth
        )
        return vol, t

    (a, ta), (b, tb) = fused(0), fused(2)
    assert ta.frames == tb.frames == 6
    assert a.n_blocks == b.n_blocks > 0
    np.testing.assert_array_equal(a.block_coords.numpy(), b.block_coords.numpy())
    np.testing.assert_array_equal(a.tsdf_sum.numpy(), b.tsdf_sum.numpy())
    np.testing.assert_array_equal(a.weight.numpy(), b.weight.numpy())


@pytest.mark.skipif(not hasattr(os, "getpriority"), reason="thread priorities are Linux's")
def test_the_reader_runs_at_the_lowest_priority_unless_it_keeps_a_pace():
    def niceness():
        yield os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert list(prefetched(niceness(), low_priority=False)) == [mine]
    assert list(prefetched(niceness())) == [max(mine, PREFETCH_NICE)]
