"""Pinning glibc's mmap threshold: done once, and a large block then really is a mapping that
goes back to the OS when freed (VmRSS drops by its size)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from handctl.recording.memory import pin_mmap_threshold

_CHILD = """
import ctypes, sys
from pathlib import Path
from handctl.recording.memory import pin_mmap_threshold

def rss_kib():
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])

pinned = pin_mmap_threshold()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
# Free one 614 KB block first: without the pin, glibc raises its threshold past it.
libc.free(libc.malloc(614_400))
grown = []
for _ in range(20):
    p = libc.malloc(614_400)
    ctypes.memset(p, 1, 614_400)
    before = rss_kib()
    libc.free(p)
    grown.append(before - rss_kib())
print(pinned, min(grown))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_a_freed_depth_frame_goes_back_to_the_os() -> None:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD], capture_output=True, text=True, check=True
    ).stdout.split()
    if out[0] != "True":
        pytest.skip("not glibc")
    assert int(out[1]) >= 500  # KiB returned on every free of a 600 KB block
    assert pin_mmap_threshold() is pin_mmap_threshold()  # cached: pinned once per process
