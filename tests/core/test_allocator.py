"""glibc's allocator hands large blocks back: a freed 8 MiB array leaves nothing resident once
``return_large_blocks`` has run, where glibc's rising threshold keeps it (before 2026-12-25 this
test checked only that the call returned True)."""

import platform
import subprocess
import sys

import pytest

PROBE = """
import sys
import numpy as np
from service.core import allocator
if sys.argv[1] == "fixed":
    assert allocator.return_large_blocks()
    assert allocator.return_large_blocks()  # once per process; a second call changes nothing
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * 4096
base = rss()
for _ in range(3):
    a = np.ones(8 << 20, np.uint8)
    del a
print((rss() - base) / 2**20)
"""


def _kept_mib(mode: str) -> float:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
    return float(out.stdout.strip())


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_a_freed_large_block_is_returned_to_the_system():
    assert _kept_mib("default") >= 6.0  # what the fix is for: glibc keeps the block
    assert _kept_mib("fixed") < 2.0
