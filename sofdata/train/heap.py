"""glibc heap settings for training loops: keep freed step buffers in the process instead of
returning them to the OS after every step.

By default glibc serves allocations above 128 KB-32 MB (adaptive) with fresh ``mmap`` calls and hands
the heap's free top back after each ``free``: every training step then pays page faults and zeroing
for its activation and gradient buffers again. Raising the mmap and trim thresholds (``mallopt``, the
same as ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` / ``MALLOC_TOP_PAD_`` in the
environment before Python starts) keeps them: the tiny tokenizer's step went from 0.47-0.48 to 0.41-0.43 s on
this 2-core machine (interleaved runs; paper-sized models gained 1.6-2x in ../shared/reference
measurements) for about a quarter more resident memory. ``SOFDATA_MALLOPT=0`` turns it off; other
C libraries (musl, macOS) are left alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3  # glibc <malloc.h>
_done = False


def keep_heap() -> bool:
    """Apply the settings once per process; True when they are in effect."""
    global _done
    if _done:
        return True
    if os.environ.get("SOFDATA_MALLOPT", "1") == "0":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = all(mallopt(param, value) == 1 for param, value in (
        (M_MMAP_THRESHOLD, 1 << 30), (M_TRIM_THRESHOLD, (1 << 31) - 1), (M_TOP_PAD, 256 << 20)))
    _done = ok
    log.debug("glibc heap kept between steps: %s", ok)
    return ok
