import platform

import pytest

from service.core import allocator


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_glibc_takes_the_fixed_mmap_threshold():
    assert allocator.return_large_blocks()
    assert allocator.return_large_blocks()  # once per process; a second call changes nothing
