"""Process-wide memory settings.

`limit_malloc_arenas()`: glibc's malloc gives every thread that allocates an arena of its own (up to 8 per
core) and keeps the pages freed in each for reuse. zarr decodes and encodes chunks on a pool of threads, so
a long streamed run touches many arenas, and its resident memory creeps up with the recording's length
although nothing is held. One arena per usable CPU (at least 2) stops the creep. Fewer is not better: with a
single arena the threads of OpenCV and the video decoder queue on its lock. Large arrays bypass the arenas
(glibc maps them directly). The measurements behind these choices are in
benchmarks/results/history-from-docstrings.md; benchmarks/scale.py measures every stage's peak memory.
A MALLOC_ARENA_MAX set in the environment is the user's choice and is kept.

`keep_freed_memory()`: a training step allocates and frees a few hundred tensors of 0.1-20 MB (the
energies' per-frame fields). glibc serves blocks above its mmap threshold (128 KiB at start, raised as it
sees them freed) with fresh mappings and gives them, and the top of its heap beyond the trim threshold,
back to the kernel when they are freed, so the next step takes a page fault for every page it writes
again. On a virtual machine a fault costs far more than the arithmetic: on the development machine the
elementwise operations of E_vol ran 4-6x slower than on memory the process kept. Raising the mmap threshold
to glibc's ceiling (32 MiB on 64-bit) and never trimming keeps the freed blocks for reuse; the cost is that
the process keeps its peak memory until it exits, which is why only the commands that train or predict
in steps of whole batches ask for it (soma train, soma infer; measured by benchmarks/train_speed.py and
benchmarks/infer_speed.py, whose in-process rows then run with it). MALLOC_MMAP_THRESHOLD_ or
MALLOC_TRIM_THRESHOLD_ set in the environment is the user's choice and is kept.

`workers_within_memory(workers, bytes_per_worker)`: the worker count a stage may start without running the
machine out of memory, from the stage's estimate of one worker's peak (e.g. capture.tracks.chunk_memory_bytes)
and the memory available now.
"""

from __future__ import annotations

import os
import sys

# glibc's mallopt parameter numbers (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -3, -8
KEPT_BLOCK_BYTES = 32 * 1024 * 1024  # glibc's largest mmap threshold on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX)


def _mallopt():
    """glibc's mallopt(param, value) -> 1 on success, or None off glibc (musl and others have none)."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes
    import ctypes.util

    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return None
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return mallopt


def limit_malloc_arenas(arenas: int | None = None) -> bool:
    """Cap glibc's malloc arenas of this process at `arenas` (None: one per usable CPU, at least 2; threads
    started later share them). Returns
    whether the cap is in force: False off glibc (other allocators do not have the problem the same way) or
    when MALLOC_ARENA_MAX is set in the environment (glibc applied it at start)."""
    mallopt = _mallopt()
    if mallopt is None or "MALLOC_ARENA_MAX" in os.environ:
        return False
    if arenas is None:
        from soma_cli.runtime.cpus import usable_cpus

        arenas = max(2, usable_cpus())
    return mallopt(_M_ARENA_MAX, int(arenas)) == 1


def keep_freed_memory() -> bool:
    """Keep the blocks this process frees for its own reuse (module docstring): glibc's mmap threshold at
    KEPT_BLOCK_BYTES, trimming off. Returns whether both are in force: False off glibc or when
    MALLOC_MMAP_THRESHOLD_ or MALLOC_TRIM_THRESHOLD_ is set in the environment (glibc applied it at start)."""
    mallopt = _mallopt()
    if mallopt is None or {"MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"} & set(os.environ):
        return False
    return (mallopt(_M_MMAP_THRESHOLD, KEPT_BLOCK_BYTES) == 1) & (mallopt(_M_TRIM_THRESHOLD, 2 ** 31 - 1) == 1)


# A worker's estimate is a measured peak; the rest of the machine (the parent, the page cache a run reads
# through, other programs started meanwhile) needs room too.
MEMORY_SHARE_FOR_WORKERS = 0.75
WORKERS_MEMORY_RULE = (f"no more workers than fit, at their estimated peak memory each, in "
                       f"{MEMORY_SHARE_FOR_WORKERS:.0%} of the memory available")


def available_memory_bytes() -> int | None:
    """Memory this process may still take: the kernel's MemAvailable (/proc/meminfo), or less where a cgroup v2
    limit (memory.max - memory.current: a container's) leaves less; None where neither can be read (not Linux)."""
    available = None
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    available = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    try:
        with open("/sys/fs/cgroup/memory.max") as limit_file, open("/sys/fs/cgroup/memory.current") as used_file:
            limit = limit_file.read().strip()
            if limit != "max":
                left = max(0, int(limit) - int(used_file.read().strip()))
                available = left if available is None else min(available, left)
    except (OSError, ValueError):
        pass
    return available


def workers_within_memory(workers: int, bytes_per_worker: float, available: int | None = None) -> int:
    """WORKERS_MEMORY_RULE: `workers` (>= 1), fewer where that many would not fit at `bytes_per_worker` each in
    MEMORY_SHARE_FOR_WORKERS of `available` bytes (None: `available_memory_bytes()`; when that is unknown too,
    `workers`); never fewer than 1."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if available is None:
        available = available_memory_bytes()
    if available is None or bytes_per_worker <= 0:
        return workers
    return max(1, min(workers, int(MEMORY_SHARE_FOR_WORKERS * available // bytes_per_worker)))
