"""soma_cli.runtime.memory: the malloc arena cap that keeps a long streamed run's RSS flat, and the setting
that keeps freed blocks for reuse in training."""

import os
import re
import subprocess
import sys
import textwrap

import pytest
from conftest import REPO

SCRIPT = textwrap.dedent("""
    import ctypes, sys, threading
    from soma_cli.runtime.memory import limit_malloc_arenas
    capped = limit_malloc_arenas(2) if sys.argv[1] == "cap" else False
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    barrier = threading.Barrier(8)
    def work():
        barrier.wait()  # all threads allocate at once: glibc then gives them arenas of their own (uncapped)
        blocks = [libc.malloc(1024) for _ in range(2000)]
        barrier.wait()
        for block in blocks:
            libc.free(block)
    threads = [threading.Thread(target=work) for _ in range(8)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    print(capped, flush=True)
    libc.malloc_stats()  # one "Arena N:" section per arena, on stderr
""")


def _run(mode: str, env: dict) -> tuple[str, int]:
    done = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, env=env, cwd=REPO,
                          check=True)
    return done.stdout.strip(), len(re.findall(r"^Arena \d+:", done.stderr, re.M))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt and malloc_stats")
def test_arena_cap_makes_threads_share_the_arenas():
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"}
    capped, arenas = _run("cap", env)
    assert capped == "True" and arenas <= 2
    free, arenas = _run("free", env)
    assert free == "False" and arenas > 2  # without the cap the 8 threads spread over more arenas
    env["MALLOC_ARENA_MAX"] = "1"
    kept, arenas = _run("cap", env)
    assert (kept, arenas) == ("False", 1)  # the user's own setting is left alone


KEEP_SCRIPT = textwrap.dedent("""
    import ctypes, sys
    from soma_cli.runtime.memory import keep_freed_memory
    kept = keep_freed_memory() if sys.argv[1] == "keep" else False

    class Info(ctypes.Structure):  # glibc's struct mallinfo2
        _fields_ = [(name, ctypes.c_size_t) for name in
                    ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
                     "fordblks", "keepcost")]
    libc = ctypes.CDLL("libc.so.6")
    libc.mallinfo2.restype = Info
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    block = libc.malloc(8 << 20)  # 8 MiB: above glibc's default mmap threshold
    mapped = libc.mallinfo2().hblkhd
    libc.free(block)
    print(kept, mapped >= 8 << 20, libc.mallinfo2().fordblks >= 8 << 20)
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt and mallinfo2")
def test_kept_memory_serves_large_blocks_from_the_heap_and_keeps_them_after_free():
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}

    def run(mode, extra=None):
        return subprocess.run([sys.executable, "-c", KEEP_SCRIPT, mode], capture_output=True, text=True,
                              env={**env, **(extra or {})}, cwd=REPO, check=True).stdout.split()

    # kept: the 8 MiB block comes from the heap (not a mapping of its own) and stays there once freed
    assert run("keep") == ["True", "False", "True"]
    # glibc's defaults: the block is a mapping of its own, returned to the kernel at free
    assert run("default") == ["False", "True", "False"]
    # the user's own setting is left alone
    assert run("keep", {"MALLOC_TRIM_THRESHOLD_": "131072"})[0] == "False"
