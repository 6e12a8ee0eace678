"""Keep a long recording's memory flat: large buffers go straight back to the OS when freed.

glibc serves an allocation above its mmap threshold (128 KiB) with its own mapping and unmaps it
on free, but by default it raises the threshold to the size of every such block freed. After the
first depth frame (614 KB) is freed, frames come from the heap instead, and the heap fragments
under the recorder's threads: resident memory grew by about 1.3 MB a minute over a take with the
camera. Pinning the threshold (which also turns the adjustment off) keeps it flat: 0.6 MB over a
4.5-minute take against 6.6 MB (``benchmarks/bench_long_take.py``). The price is a fresh mapping,
and its page faults, for every large buffer: the recorder pins it for real-time takes only
(live rigs, ``--realtime``), which run for long; a fast simulated take and the rest of a
``handctl demo`` keep glibc's default (pinned, the demo took 112 s instead of 75 s).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys

__all__ = ["MMAP_THRESHOLD_BYTES", "pin_mmap_threshold"]

MMAP_THRESHOLD_BYTES = 128 * 1024
_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter (malloc.h)


@functools.cache
def pin_mmap_threshold(threshold: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Pin glibc's mmap threshold for this process (once); False where there is no glibc."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False  # not glibc (musl has no mallopt): nothing to pin
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, int(threshold)))
