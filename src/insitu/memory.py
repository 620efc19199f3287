"""Giving freed memory back to the operating system between processing stages.

numpy's and torch's arrays below glibc's mmap threshold (128 KiB, raised up to 32 MiB as
large blocks are freed) come from malloc's heaps, and glibc returns a heap's free pages only
from its top: the fusion's per-frame temporaries and the post-processing's slices, freed in
between long-lived arrays, stay resident and count towards the process's peak in every
later stage. :func:`trim_heap` hands those pages back (``malloc_trim``, which since glibc
2.8 releases free pages anywhere in every arena, not only at the top); processing calls it
where a stage has just freed its largest arrays.
"""

from __future__ import annotations

import ctypes
import mmap
import os
import sys
from functools import cache


@cache
def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None)  # the C library this process runs on
    except OSError:
        return None


@cache
def _malloc_trim():
    libc = _libc()
    fn = getattr(libc, "malloc_trim", None) if libc is not None else None  # glibc only
    if fn is not None:
        fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


M_ARENA_MAX = -8
"""glibc's ``mallopt`` parameter for the most malloc arenas (``malloc.h``)."""


def limit_malloc_arenas(n: int) -> bool:
    """At most ``n`` malloc arenas for the threads of this process (glibc's default is 8 per
    core): every thread that allocates (torch's and numba's workers, the encoder's and the
    server's threads) otherwise gets an arena of its own, whose freed pages stay resident
    beside the others' (a ScanNet room at 2 cm peaked at 2.0 GB with the default, 1.8 GB with
    two arenas; RedKitchen at 2 cm is the same either way, at the same speed). Left to the
    user where ``MALLOC_ARENA_MAX`` is set; False where the C library is not glibc."""
    if "MALLOC_ARENA_MAX" in os.environ or n < 1:
        return False
    libc = _libc()
    fn = getattr(libc, "mallopt", None) if libc is not None else None
    if fn is None or _malloc_trim() is None:  # musl has mallopt as a no-op, no malloc_trim
        return False
    fn.argtypes, fn.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(fn(M_ARENA_MAX, int(n)))


def trim_heap() -> bool:
    """Return the C heap's free pages to the operating system; False where the C library
    cannot (not glibc) or nothing was released. A few milliseconds for a gigabyte of heap."""
    fn = _malloc_trim()
    return bool(fn(0)) if fn is not None else False


def release_mapped_pages(array) -> bool:
    """Hand back the resident pages of a read-only memory-mapped array (a stored scene's)
    once it has been read through and will not be read again soon: they stay in the page
    cache and are read back from it if the array is used again (``MADV_DONTNEED`` on a map
    that was never written loses nothing). False, and nothing done, for arrays in memory,
    writable maps, or where the platform has no ``madvise``."""
    if getattr(array, "flags", None) is None or array.flags.writeable:
        return False
    base = array
    while base is not None and not isinstance(base, mmap.mmap):
        base = getattr(base, "base", None)
    if base is None or not hasattr(base, "madvise") or not hasattr(mmap, "MADV_DONTNEED"):
        return False
    base.madvise(mmap.MADV_DONTNEED)
    return True
