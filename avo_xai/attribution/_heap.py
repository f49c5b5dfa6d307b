"""Keep freed memory in the process while integrated gradients runs.

PyTorch's CPU allocator is plain malloc. glibc serves blocks above its mmap threshold (at most
32 MiB, raised on the fly) straight from the kernel and unmaps them when freed, so every IG step
of a large model pages in its activations and oneDNN's reordered weights afresh (the README's
performance section gives the page-fault counts, with and without this). jemalloc or tcmalloc
would need LD_PRELOAD before start; mallopt does the same job from inside, and only while the
block runs: afterwards glibc's default thresholds are set again and the heap is trimmed, so the
rest of the process (and a notebook kernel) gets its memory back. Written by hand because no
library exposes mallopt; a no-op where the C library is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform
import threading
from collections.abc import Iterator
from contextlib import contextmanager

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameters (malloc.h)
_GLIBC_DEFAULT = 128 * 1024  # glibc's initial trim and mmap thresholds
_KEEP = 1 << 30  # blocks up to 1 GiB come from the heap; the heap shrinks only past 1 GiB free

_lock = threading.Lock()
_depth = 0


def _libc():
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


_LIBC = _libc()


@contextmanager
def retained_heap() -> Iterator[None]:
    """Within the block freed memory stays with the process (re-entrant, thread-safe)."""
    global _depth
    with _lock:
        if _depth == 0 and _LIBC is not None:
            if not _LIBC.mallopt(_M_MMAP_THRESHOLD, _KEEP):  # C libraries that cap it: their cap
                _LIBC.mallopt(_M_MMAP_THRESHOLD, 32 << 20)
            _LIBC.mallopt(_M_TRIM_THRESHOLD, _KEEP)
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _LIBC is not None:
                _LIBC.mallopt(_M_MMAP_THRESHOLD, _GLIBC_DEFAULT)
                _LIBC.mallopt(_M_TRIM_THRESHOLD, _GLIBC_DEFAULT)
                _LIBC.malloc_trim(0)


def active() -> bool:
    """Whether a retained_heap block is running (for tests)."""
    return _depth > 0
