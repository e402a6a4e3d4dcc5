"""glibc's allocator told to hand large blocks straight back to the system.

glibc serves an allocation from ``mmap`` (returned at ``free``) when it is above a threshold that
starts at 128 KiB and rises, each time such a block is freed, up to 32 MiB; below it, blocks come
from heaps that keep their pages. A match allocates and frees arrays of one to tens of MiB all
along its strips and levels, so with the rising threshold they stay resident after use and the
peak RSS of a pair of a few megapixels grows well past what the match holds (about a fifth more
at 2048^2: ``python -m benchmarks.memory_large --sizes 2048 --memory-mb 256 --nodata``). A fixed
threshold keeps the peak near what ``service.pipeline.memory`` counts.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

#: mallopt's parameter number for the mmap threshold (glibc's malloc.h)
M_MMAP_THRESHOLD = -3
#: blocks from this size up are mapped on their own and unmapped when freed (bytes)
MMAP_THRESHOLD_BYTES = 1 << 20

_done = False


def return_large_blocks(threshold: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Fix glibc's mmap threshold at ``threshold`` bytes for this process, once; False where the
    C library has no ``mallopt`` (not Linux, musl) and nothing changed."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    _done = bool(mallopt(M_MMAP_THRESHOLD, threshold))
    return _done
