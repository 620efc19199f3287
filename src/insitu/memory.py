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
import re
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


GPU_LIBRARIES = re.compile(
    r"/(?:nvidia/[^/]+/lib/|libtorch_cuda[^/]*\.so|libc10_cuda\.so|libcaffe2_nvrtc\.so)[^/]*$"
)
"""Paths of the GPU libraries a CUDA build of torch maps at import: NVIDIA's wheels
(cuBLAS, cuBLASLt, NVRTC, nvJitLink, cuDNN, NCCL, ...) and torch's own CUDA parts."""


@cache
def release_gpu_library_code() -> int:
    """Hand back the resident code pages of the GPU libraries that a CUDA build of torch maps
    at import, in a process that will not run them; returns the bytes of mappings released
    (0 where nothing was, or where the platform has no ``/proc/self/smaps`` or ``madvise``).

    Importing the pinned torch build left about 190 MB of those libraries' code resident in
    every process (cuBLASLt 60 MB, NVRTC 53, nvJitLink 22, torch's CUDA part 19, ...), a fifth
    of a 2 cm scene's peak, for code a CPU never runs. Only executable mappings none of whose
    pages were written (no private dirty pages) are released: every page of such a mapping is
    the file's, so nothing is lost, and if the code is ever run (a CUDA device used later in
    the process) its pages are read back from the page cache. Once per process."""
    libc = _libc()
    madvise = getattr(libc, "madvise", None) if libc is not None else None
    if madvise is None or not hasattr(mmap, "MADV_DONTNEED"):
        return 0
    madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    madvise.restype = ctypes.c_int
    try:
        with open("/proc/self/smaps") as f:
            smaps = f.read().splitlines()
    except OSError:
        return 0
    candidates, current = [], None
    for line in smaps:
        head = line.split(maxsplit=5)
        if head and "-" in head[0] and len(head) >= 5:  # a mapping's first line
            current = None
            if len(head) == 6 and head[1] == "r-xp" and GPU_LIBRARIES.search(head[5].strip()):
                lo, hi = (int(x, 16) for x in head[0].split("-"))
                current = [lo, hi, True]
                candidates.append(current)
        elif current is not None and line.startswith("Private_Dirty:"):
            current[2] = int(line.split()[1]) == 0
    released = 0
    for lo, hi, clean in candidates:
        # A private file mapping's dropped pages are read back from the file when touched.
        if clean and madvise(lo, hi - lo, mmap.MADV_DONTNEED) == 0:
            released += hi - lo
    return released


def anonymous_map(nbytes: int) -> mmap.mmap:
    """``nbytes`` of zero pages the kernel hands out when first written."""
    # Private: a shared anonymous map is a fixed-size shmem object, and its pages past the
    # original size fault (SIGBUS) after mremap grows it (the fusion's pooled rows grow so).
    return mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)


LAZY_ZEROS_BYTES = 1 << 20
"""Zero arrays at least this large get an anonymous map of their own (:func:`lazy_zeros`)."""


def lazy_zeros(shape: tuple[int, ...], dtype):
    """A zero array whose pages cost memory only once written, whatever the C heap holds.

    ``np.zeros`` is calloc, which is lazy only when it maps fresh memory: in a process whose
    heap holds a large freed block (a long session, a test worker) calloc reuses that block
    and clears it, touching every page (a pooled channel's 33.5 MB of spare slots became
    resident that way). An anonymous map of its own is zero pages the kernel supplies on
    first write, unmapped when the array goes."""
    import numpy as np  # here: `import insitu` (this module) stays numpy-free for the CLI

    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if nbytes < LAZY_ZEROS_BYTES:
        return np.zeros(shape, dtype)
    return np.frombuffer(anonymous_map(nbytes), dtype=dtype).reshape(shape)
