"""Keep the host memory that XLA frees between steps, instead of returning it to the kernel.

XLA's CPU runtime allocates each call's temporaries as one large block (1.3 GiB for the swin_t
train step at batch 8) and frees it when the call ends. glibc serves blocks that large with a
fresh ``mmap`` and returns them with ``munmap``, so every step faults in every page again
(~340k page faults and ~0.6 s of kernel time per swin_t step on the 2-core VM we measure on,
about 14 % of the step's wall time). :func:`retain_freed_memory` tells glibc to serve large
blocks from its heap and not to trim it, so the second and later steps reuse the memory the
first one faulted in. Peak memory is unchanged; the process keeps its high-water mark.

Call it before JAX starts its CPU thread pool (before the first computation): it limits glibc
to one malloc arena, and threads that already have their own arena keep it (their large blocks
would still be mapped afresh). It is a no-op (returning False) where glibc is not the C library.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

# mallopt parameters (glibc's malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
M_ARENA_MAX = -8
_TRIM_THRESHOLD = 2**31 - 1  # the largest value mallopt accepts (an int): ~2 GiB of free top


def retain_freed_memory() -> bool:
    """Set glibc's malloc to reuse freed memory (one arena, no mmap, no trimming); True if set."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    settings = ((M_ARENA_MAX, 1), (M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, _TRIM_THRESHOLD))
    return all(mallopt(param, value) == 1 for param, value in settings)
