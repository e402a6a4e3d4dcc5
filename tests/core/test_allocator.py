"""How a match's memory is allocated (``service.core.allocator``), measured in a child process:
a freed block under the mmap threshold is reused without a page fault and handed back by
``release``; a freed block over it leaves nothing resident."""

import json
import platform
import subprocess
import sys

import pytest

PROBE = """
import json, resource, sys
import numpy as np
from service.core import allocator
tuned = sys.argv[1] == "tuned"
if tuned:
    assert allocator.tune()
    assert allocator.tune()  # once per process; a second call changes nothing
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * 4096 / 2**20
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
out = {}
base = rss()
a = np.ones(8 << 20, np.uint8)  # under the threshold
del a
f = faults()
for _ in range(3):
    a = np.ones(8 << 20, np.uint8)
    del a
out["faults_again"] = faults() - f
out["kept_small"] = rss() - base
allocator.release()
out["kept_after_release"] = rss() - base
base = rss()
b = np.ones(64 << 20, np.uint8)  # over it
del b
out["kept_large"] = rss() - base
print(json.dumps(out))
"""


def _probe(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_freed_blocks_are_reused_then_handed_back():
    tuned = _probe("tuned")
    # 8 MiB is 2048 pages: each np.ones of it again faults none of them in
    assert tuned["faults_again"] < 200, tuned
    assert tuned["kept_small"] >= 6.0, tuned  # kept for the next block
    assert tuned["kept_after_release"] < 2.0, tuned
    assert tuned["kept_large"] < 2.0, tuned
    default = _probe("default")  # glibc's first threshold (128 KiB) maps the block afresh
    assert default["faults_again"] > 2 * tuned["faults_again"] + 100, (default, tuned)
