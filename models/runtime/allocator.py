"""Keep freed memory in the process instead of handing it back to the OS after every batch.

The particle filter and the likelihood allocate and free the same few-MB activations (trials ×
particles × 256 hidden units) thousands of times per fit. glibc serves blocks that large with
mmap, or trims them off the heap top once freed, so allocations fault their pages in afresh: at
N = 500 trials and 32 particles the filter spent about a tenth of its time in the first touch of
new output buffers (aten::copy_ of 8192 × 256 blocks in a profile). With blocks up to 32 MiB kept
on the heap and up to 1 GiB of freed memory kept at its top (and the M-step's prefix tree built
once, see likelihood.draw_chunks), a whole fit (500 trials, the defaults, one thread) took 653 s
instead of 683 s, with bit for bit the same result.

    retain_freed_memory()  ->  whether the setting took (False off glibc)
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

M_TRIM_THRESHOLD = -1  # glibc mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # glibc's largest allowed: blocks up to this come from the heap
TRIM_THRESHOLD = 1 << 30  # freed memory at the heap top kept before trimming


@functools.cache
def retain_freed_memory() -> bool:
    """Set the process's malloc to keep freed blocks for reuse (once per process; idempotent).
    Process-wide on purpose: the fit's tensors are the process's allocations. The price is up to
    TRIM_THRESHOLD of resident memory that would otherwise have been returned between batches."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS): leave the allocator as it is
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
