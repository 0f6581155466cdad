"""glibc malloc settings for every process of a job: keep freed buffers for reuse.

    ALLOCATOR_ENV      # for processes not started yet (Ray workers): glibc reads it at start
    tune_allocator()   # for this process, now (mallopt); False where there is no glibc

Why: the job's hot buffers are a few hundred KB (an insert chunk is about
300 KB encoded, Ray copies it on both sides, a sampled reply is about
100 KB). glibc serves blocks above its mmap threshold (128 KB at first) with
fresh mappings and returns freed heap tops over its trim threshold to the
kernel, so such a buffer is often new memory that page-faults in page by
page, several microseconds a page in a VM. Raising both thresholds lets
freed blocks be reused. Measured on the 2-core machine: encoding a chunk
took 450 us with glibc's defaults against 114 us with these settings (in
the same minute), and a shard's CPU per inserted item fell by about a fifth.
The cost is memory that stays mapped: freed blocks of up to the mmap
threshold stay in the heap for reuse, and each arena (glibc makes up to 8 per
core for a threaded process) keeps up to the trim threshold free at its top.
The default job's peak did not change measurably (docs/benchmarks.md, and a
10-minute soak); a long run on a many-core node has not been measured.
Applied to the driver when it starts the embedded Ray, and to every Ray
worker of a job (through WORKER_ENV, locally and on a cluster); Ray's own
processes inherit it locally.
"""

from __future__ import annotations

import ctypes
import ctypes.util

MMAP_THRESHOLD_BYTES = 4 << 20
TRIM_THRESHOLD_BYTES = 32 << 20
# glibc's own names for these settings, read once at a process's start.
ALLOCATOR_ENV = {
    "MALLOC_MMAP_THRESHOLD_": str(MMAP_THRESHOLD_BYTES),
    "MALLOC_TRIM_THRESHOLD_": str(TRIM_THRESHOLD_BYTES),
}
# mallopt() parameter numbers (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def tune_allocator() -> bool:
    """Apply the same settings to this running process; False (and nothing
    changed) where the C library is not glibc."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt; macOS neither)
        return False
    return (
        mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1 and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
    )
