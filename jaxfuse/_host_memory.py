"""Host memory: the memory free for a job, and allocator settings on Linux (glibc) for
large batched outputs and for the threads of a sequence run.

XLA on the CPU allocates its output arrays with ``malloc``. glibc serves any request
above its mmap threshold (at most 32 MiB when left to adjust itself) with a fresh
``mmap`` and unmaps it on ``free``, so every call that returns such an array touches
new pages and takes one page fault per 4 KiB while writing it. A vmapped batch of
x20 upsampled scans (7.4 MB of points per frame) crosses that line at 5 frames and
then runs at about half speed (``benchmarks/range_speed.py`` counts the faults).
"""

from __future__ import annotations

import ctypes
import platform
import resource

__all__ = ["available_memory", "keep_host_buffers", "limit_malloc_arenas"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
_INT_MAX = 2**31 - 1
_MAX_BYTES = 1 << 30


def available_memory() -> int | None:
    """Bytes this process can hold in all, about: what it holds (its resident set, which
    it reuses) and the system's ``MemAvailable`` (Linux), or the address-space limit
    (``ulimit -v``) where that is smaller. A run's own buffers thus do not count against
    its later frames. None where neither is known."""
    limits = []
    try:
        with open("/proc/meminfo") as f:
            free = [int(line.split()[1]) * 1024 for line in f
                    if line.startswith("MemAvailable:")]
        with open("/proc/self/statm") as f:
            held = int(f.read().split()[1]) * resource.getpagesize()
        limits += [free[0] + held] if free else []
    except (OSError, ValueError, IndexError):
        pass
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        limits.append(soft)
    return min(limits) if limits else None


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
    libc = _glibc()
    if libc is None:
        return False
    ok_trim = libc.mallopt(_M_TRIM_THRESHOLD, min(2 * max_bytes, _INT_MAX))
    ok_mmap = libc.mallopt(_M_MMAP_THRESHOLD, max_bytes)
    return bool(ok_trim and ok_mmap)


def limit_malloc_arenas(*, count: int = 2) -> bool:
    """Let the threads started from now on share ``count`` glibc malloc arenas.

    glibc gives a thread that starts allocating its own arena while there are fewer
    than 8 per core; XLA's CPU backend alone starts 15 such threads. Each arena keeps
    the memory its frames were allocated in, so a sequence run whose loader, writer
    and XLA threads pass frame-sized arrays between them holds more as it runs, and
    its peak grows with the drive's length. With two arenas, the peak of ``jaxfuse
    upsample DRIVE --factor 10`` over 500 frames fell from 730-767 to 543-664 MiB, at
    the same CPU a frame (``benchmarks/range_speed.md``; the upper end is frames queued
    for the writers while the host was busy, which :class:`~jaxfuse.batch.FrameWriter`
    now bounds more tightly).
    The CLI calls it before JAX starts its backend. Returns ``False`` (and changes
    nothing) where the C library is not glibc.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    libc = _glibc()
    return libc is not None and bool(libc.mallopt(_M_ARENA_MAX, count))


def _glibc():
    """The C library this process runs on, where it is glibc (``mallopt``'s options are
    glibc's); else None. (The process's own symbols: ``ctypes.util.find_library`` would
    cost 1.5 ms of every CLI start.)"""
    if platform.libc_ver()[0] != "glibc":
        return None
    return ctypes.CDLL(None)
