"""soma_cli.runtime.memory: the malloc arena cap that keeps a long streamed run's RSS flat."""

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
