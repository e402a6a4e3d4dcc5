"""How a match's memory is allocated: glibc's heap keeps the blocks a strip frees for the strip's
next ones, and hands them back to the system at each strip's end and after the match.

A match allocates and frees arrays of one to tens of MiB all along its strips and levels (row
blocks, the classifier's batches, the strips' volumes: some 10 GiB over a 1024^2 pair with the
default). glibc serves a block from ``mmap`` when it is above a threshold (from 128 KiB, rising
each time such a block is freed, up to 32 MiB), and every page of such a block is faulted in and
zeroed afresh. Until 2026-12-25 the threshold was fixed at 1 MiB, so that freed blocks left the
RSS at once: the default then spent about 30% of its time in page faults (``python -m
benchmarks.allocator``, ``docs/performance.md``, "The allocator"). Now:

- blocks under ``MMAP_THRESHOLD_BYTES`` (32 MiB, the largest threshold glibc takes, fixed so that
  it does not depend on what ran before) come from glibc's heaps (one per thread), which keep up
  to ``TRIM_THRESHOLD_BYTES`` free at their top: what one row block or batch frees, the next one
  reuses without a fault (``service.pipeline.memory.HEAP_KEPT_MB`` counts what they keep). One
  heap for all threads (``M_ARENA_MAX`` 1) kept the peak lower but was slower in a process that
  runs other work beside (``benchmarks.peers``: Pandora);
- larger blocks (the strips' volumes) are mapped on their own and unmapped when freed;
- ``release`` (``malloc_trim``) hands the heap's free pages back at the end of each strip
  (``level.match_strips``) and of each match, so that the peak follows what a strip holds
  (``service.pipeline.memory``) and a worker between jobs holds what it holds.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys

#: mallopt's parameter numbers (glibc's malloc.h)
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
#: blocks from this size up are mapped on their own and unmapped when freed (bytes; glibc takes
#: at most 32 MiB)
MMAP_THRESHOLD_BYTES = 32 << 20
#: free bytes the heap keeps at its top before it gives pages back to the system
TRIM_THRESHOLD_BYTES = 64 << 20

_tuned: bool | None = None


@functools.cache
def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.malloc_trim.argtypes = [ctypes.c_size_t]
        return libc
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return None


def tune() -> bool:
    """Set this process's allocation as the module says, once (later calls change nothing);
    False where the C library is not glibc's (nothing changed)."""
    global _tuned
    if _tuned is None:
        libc = _libc()
        _tuned = libc is not None and all(
            libc.mallopt(param, value)
            for param, value in (
                (M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES),
                (M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES),
            )
        )
    return _tuned


def release() -> None:
    """Hand the heap's free pages back to the system (after a strip, after a match)."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)
