"""Process-wide memory settings.

`limit_malloc_arenas()`: glibc's malloc gives every thread that allocates an arena of its own (up to 8 per
core) and keeps the pages freed in each for reuse. zarr decodes and encodes chunks on a pool of threads, so
a long streamed run touches many arenas, and its resident memory creeps up with the recording's length
although nothing is held: measured on `soma export -f pc2` of a 30,000- and a 3,000-frame predictions store,
the Python-level peak (tracemalloc) was 65 MB for both, the peak RSS 0.14 vs 0.11 GiB; with one arena
0.11 vs 0.11 GiB (two: 0.12-0.13), at the same speed; `soma infer` of 3,000 frames 0.54 GiB instead of 0.60
(benchmarks/scale.py measures every stage). Large arrays bypass the arenas (glibc maps them directly), so
the threads share the one arena's lock only for small allocations.
A MALLOC_ARENA_MAX set in the environment is the user's choice and is kept.
"""

from __future__ import annotations

import os
import sys

MALLOC_ARENAS = 1
_M_ARENA_MAX = -8  # glibc's mallopt parameter number (malloc.h)


def limit_malloc_arenas(arenas: int = MALLOC_ARENAS) -> bool:
    """Cap glibc's malloc arenas of this process at `arenas` (threads started later share them). Returns
    whether the cap is in force: False off glibc (other allocators do not have the problem the same way) or
    when MALLOC_ARENA_MAX is set in the environment (glibc applied it at start)."""
    if not sys.platform.startswith("linux") or "MALLOC_ARENA_MAX" in os.environ:
        return False
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return mallopt(_M_ARENA_MAX, int(arenas)) == 1
