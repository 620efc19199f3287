"""Frames decoded ahead: a capture's next frames are read and decoded on a thread of their own
while the caller encodes and fuses the current one.

Decoding a 640 x 480 RGB-D frame (a JPEG or PNG and a 16-bit PNG) takes about 10 ms on this
project's CPU: longer than fusing it at 4 cm, or than reading its features from the cache.
The image decoders run in C without the GIL, so the reading thread overlaps with the
encoder's and the fusion's kernels. It runs at the lowest priority: on a machine whose cores
the encoder keeps busy, a reading thread at normal priority took their time (the encoder
went 85 -> 105 ms a frame), a niced one only what they leave idle.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

PREFETCH_FRAMES = 2
"""Frames decoded ahead of the one being fused: enough to hide a slow read, few enough that
the memory they hold (2 x 2.1 MB at 640 x 480) does not matter."""

PREFETCH_NICE = 19
"""The reading thread's niceness: it runs on CPU time the encoder and the fusion leave idle."""

_END = object()


def prefetched(
    items: Iterable[T], depth: int = PREFETCH_FRAMES, *, low_priority: bool = True
) -> Iterator[T]:
    """The items of ``items`` in order, produced up to ``depth`` ahead by a background thread
    (at the lowest priority unless ``low_priority`` is False: a producer that must keep a
    pace of its own, such as a live stream's sender, runs at the caller's).

    An exception raised while producing an item is raised here, after the items before it.
    When the caller stops early (breaks out of its loop, or the generator is closed), the
    thread stops at its next item and ``items`` is closed if it is a generator; nothing is
    left running. ``depth`` < 1 iterates ``items`` in the caller's thread.
    """
    if depth < 1:
        yield from items
        return
    slots: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(entry) -> bool:
        while not stop.is_set():
            try:
                slots.put(entry, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        if low_priority:
            _yield_cpu()
        it = None
        try:
            it = iter(items)
            for item in it:
                if not put((item, None)):
                    return
            put((_END, None))
        except BaseException as exc:  # handed to the consumer, raised in its thread
            put((_END, exc))
        finally:
            close = getattr(it, "close", None)
            if callable(close):
                close()

    worker = threading.Thread(target=produce, name="insitu-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            item, exc = slots.get()
            if exc is not None:
                raise exc
            if item is _END:
                return
            yield item
    finally:
        stop.set()
        worker.join()


def _yield_cpu() -> None:
    """Lower the calling thread's priority (on Linux niceness is per thread)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), PREFETCH_NICE)
    except (AttributeError, OSError):  # not Linux, or not allowed: keep the priority
        pass
