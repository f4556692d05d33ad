"""Checks shared by the --resume tests of the store-writing stages (triangulate, filter, residuals).

A run is interrupted as Ctrl-C interrupts it, after a given number of finished tasks
(soma_cli.formats.store.INTERRUPT_AFTER_ENV: the same place on every run, which a signal sent from outside
cannot promise on inputs this small), then continued with --resume.
"""

from __future__ import annotations

import json

import numpy as np
from conftest import run_soma

from soma_cli.formats.store import INTERRUPT_AFTER_ENV, open_store, partial_path

EXIT_INTERRUPTED = 130


def interrupt_after(args, out, tasks: int):
    """Run `soma ARGS -o OUT --resume`, stopped after `tasks` finished tasks: it exits 130 and leaves only the
    partial store."""
    result = run_soma(*args, "-o", out, "--resume", env={INTERRUPT_AFTER_ENV: str(tasks)})
    assert result.returncode == EXIT_INTERRUPTED, result.stderr
    assert not out.exists() and partial_path(out).exists(), result.stderr
    return result


def resumed_tasks(result) -> int | None:
    """How many finished tasks the run says it took over ('resuming, K of N tasks already done'), or None."""
    assert result.returncode == 0, result.stderr
    if "resuming, " not in result.stderr:
        return None
    return int(result.stderr.split("resuming, ")[1].split(" of ")[0])


def manifest(result) -> dict:
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


def assert_same_store(a, b, kind: str, ignored=("created_by",)) -> None:
    """Every array (values, dtype, chunks) and every attribute but `ignored` (the command line) of the stores a, b."""
    one, other = open_store(a, kind), open_store(b, kind)
    names = sorted(name for name, _ in one.group.arrays())
    assert names == sorted(name for name, _ in other.group.arrays())
    for name in names:
        x, y = one[name], other[name]
        assert x.dtype == y.dtype and x.shape == y.shape and x.chunks == y.chunks, name
        np.testing.assert_array_equal(x[...], y[...], err_msg=name)
    assert {k: v for k, v in one.attrs.items() if k not in ignored} == \
        {k: v for k, v in other.attrs.items() if k not in ignored}


def check_resume(args, out, *, tasks: int, kind: str, changed_args, reference=None) -> None:
    """`soma ARGS` interrupted after `tasks` tasks and resumed gives the store and manifest of an uninterrupted
    run (`reference`: (its store, its manifest), else made here); interrupted again and rerun with
    `changed_args` added, it starts afresh."""
    if reference is None:
        path = out.with_name("uninterrupted-" + out.name)
        reference = path, manifest(run_soma(*args, "-o", path))
    reference, expected = reference
    interrupt_after(args, out, tasks)
    result = run_soma(*args, "-o", out, "--resume")
    assert resumed_tasks(result) == tasks, result.stderr
    assert_same_store(reference, out, kind)
    record = manifest(result)
    assert {k: v for k, v in record.items() if k != "path"} == {k: v for k, v in expected.items() if k != "path"}
    other = out.with_name("changed-" + out.name)
    interrupt_after(args, other, tasks)
    result = run_soma(*args, *changed_args, "-o", other, "--resume")
    assert resumed_tasks(result) is None, result.stderr  # other options: nothing of the first run is reused
