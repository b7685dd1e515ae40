"""Steady frame times on glibc: keep freed memory in the process instead of giving it back.

A frame allocates and frees the same few large blocks every time (points, per-point
features, BEV maps: up to tens of MB). With glibc's default policy some of them are mapped
fresh from the kernel in one frame and reused from the heap in the next, whatever the heap
happens to hold, and a fresh block costs one page fault per 4 KB page. On this 2-core CPU that
made the PointPillars pillar encoder take 37 ms in some frames and 50-60 ms in others on the
same drive (~8.5k-17k minor faults per frame, counted with ``getrusage``, 2026-12-15); a
deadline scheduler calibrated on the fast frames then misses on the slow ones.

:func:`keep_freed_memory` fixes the policy with ``mallopt``: blocks up to 32 MB (the largest
threshold glibc accepts) come from the heap, and the heap keeps up to 1 GiB of freed memory
instead of trimming it. With it the same drive ran 30-37 ms and ~0 faults a frame. The cost is
that the process keeps its peak heap, as CUDA's caching allocator does on a GPU. It changes
the whole process, so the runtime calls it only for measured timing (see
:class:`mural.anytime.runtime.AnytimeDetector`) and calibration calls it too, so that the
latency file is measured under the same policy as the frames it predicts.

Python's own allocator and torch expose nothing for this, so this is a small ctypes call;
on a C library without ``mallopt`` (macOS, musl) it does nothing and says so.
"""

from __future__ import annotations

import ctypes
import ctypes.util

# glibc's <malloc.h>
M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 32 << 20  # glibc refuses more (HEAP_MAX_SIZE / 2 on 64-bit)
TRIM_THRESHOLD = 1 << 30
TOP_PAD = 64 << 20

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Set glibc's malloc to keep freed memory (see the module doc); True when it is set.
    Idempotent: later calls return the first call's answer."""
    global _applied
    if _applied is None:
        _applied = _mallopt_all()
    return _applied


def _mallopt_all() -> bool:
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt if name else None
    except (OSError, AttributeError):
        mallopt = None
    if mallopt is None:
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    settings = ((M_MMAP_THRESHOLD, MMAP_THRESHOLD), (M_TRIM_THRESHOLD, TRIM_THRESHOLD),
                (M_TOP_PAD, TOP_PAD))
    return all(mallopt(option, value) == 1 for option, value in settings)
