"""Host allocator setting for large batched outputs on Linux (glibc).

XLA on the CPU allocates its output arrays with ``malloc``. glibc serves any request
above its mmap threshold (at most 32 MiB when left to adjust itself) with a fresh
``mmap`` and unmaps it on ``free``, so every call that returns such an array touches
new pages and takes one page fault per 4 KiB while writing it. A vmapped batch of
x20 upsampled scans (7.4 MB of points per frame) crosses that line at 5 frames and
then runs at about half speed (``benchmarks/range_speed.py`` counts the faults).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

__all__ = ["keep_host_buffers"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_INT_MAX = 2**31 - 1
_MAX_BYTES = 1 << 30


def keep_host_buffers(*, max_bytes: int = 1 << 30) -> bool:
    """Let glibc reuse freed memory for arrays up to ``max_bytes`` instead of unmapping it.

    Sets glibc's mmap threshold to ``max_bytes`` and its trim threshold to twice that
    (capped at 2 GiB), for the whole process, from now on: batched outputs below the
    threshold come from the heap and their pages stay mapped between calls. The cost
    is memory: the process keeps freed memory instead of returning it to the system.
    With 32-frame programs, peak RSS grew with the length of a run (a 500-frame
    upsample run of ``benchmarks/batch_speed.py``: 749 MiB against 500 MiB). One-frame
    steps of x10 upsampling on a 64-beam scan (15 MB of points a frame) fault in about
    2,000 fresh pages a call without it and 235 with it, yet the upsampling CLI ran no
    faster with it and its peak memory grew more, so the CLI leaves it off
    (``benchmarks/range_speed.md``). Call it once, before repeated large calls. Returns
    ``False`` (and changes nothing) where the C library is not glibc.
    """
    if not 0 < max_bytes <= _MAX_BYTES:
        raise ValueError(f"max_bytes must be between 1 and {_MAX_BYTES} (1 GiB), got {max_bytes}")
    if platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    ok_trim = libc.mallopt(_M_TRIM_THRESHOLD, min(2 * max_bytes, _INT_MAX))
    ok_mmap = libc.mallopt(_M_MMAP_THRESHOLD, max_bytes)
    return bool(ok_trim and ok_mmap)
