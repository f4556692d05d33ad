"""Running independent tasks on local worker processes or on a Dask cluster.

`run_tasks(function, tasks, workers=..., scheduler=...)` calls `function(task)` for every task and
yields `(index, result)` as tasks finish (in any order; the caller puts results where they belong).
`function` must be a module-level function and tasks and results picklable: they travel to other
processes (or machines) and back.

- workers == 1 and no scheduler: in this process, in order (no pickling), with OpenCV on one thread
  (`one_opencv_thread`): one worker is one core's work, as each pool worker is, so that `--workers N` means
  N cores (OpenCV's own threads scale worse than worker processes: benchmarks/results/history-from-docstrings.md).
  With workers None and a single task, OpenCV keeps its threads.
- Local (the default): a pool of `workers` processes started with the *spawn* method. Fork is not
  used: a process forked after OpenCV (or torch) started its thread pool can deadlock in the child.
  Workers ignore Ctrl-C (the parent stops them), and run one thread each (`limit_threads`) since
  the pool already uses every core.
- Dask (`scheduler` ADDRESS, or the DASK_SCHEDULER_ADDRESS environment variable): a
  dask.distributed.Client connected to that scheduler; the cluster's workers must be able to import
  soma_cli (the same version). Each task starts with `limit_threads` too.
Each task costs a few milliseconds of overhead and the pool takes up to a second to start, so tasks should
take >= 100 ms (for detection: frame ranges, not single frames).

`default_workers(n_tasks)` is the number of worker processes when none is given: the CPUs this
process may use (os.sched_getaffinity), at most the number of tasks.

Results. A task either returns its result to the parent, which writes it (detect, triangulate, eval), or
writes its own part of the output store and returns only small summaries (filter, residuals):
`chunk_tasks` cuts the time axis into ranges of whole zarr chunks, so no two tasks write one chunk, and
`output_array` opens an array of the partial store (soma_cli.formats.store) for writing, only while the run
that started the task (`open_output`) writes that store. Writing in the
worker keeps the chunk data off the scheduler and out of the parent's memory; it needs the output folder
at the same path on every worker (a shared file system), as the inputs are. A task that Dask reruns
(its worker died) writes the same chunks again with the same values.
Paths in tasks are absolute (`absolute`): a cluster's workers run in folders of their own.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

from soma_cli.errors import InputError
from soma_cli.runtime.cpus import usable_cpus

SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"
DEFAULT_WORKERS_RULE = "the number of CPUs this process may use, at most the number of tasks"

_threads_limited = False


def default_workers(n_tasks: int | None = None) -> int:
    """DEFAULT_WORKERS_RULE: usable CPUs, at most n_tasks (>= 1)."""
    count = usable_cpus()
    if n_tasks is not None:
        count = min(count, max(1, int(n_tasks)))
    return count


def absolute(path) -> str:
    """The path as an absolute string, for a task that may run in another working folder (a Dask worker)."""
    return os.path.abspath(os.fspath(path))


def chunk_tasks(n_frames: int, chunk_frames: int, task_frames: int) -> list[tuple[int, int]]:
    """Frame ranges [start, stop) covering [0, n_frames), each of whole chunks of chunk_frames frames (the last
    may be shorter): task_frames rounded up to a multiple of chunk_frames per task, >= 1 chunk."""
    if chunk_frames < 1 or task_frames < 1:
        raise ValueError(f"chunk_frames and task_frames must be >= 1, got {chunk_frames}, {task_frames}")
    step = -(-int(task_frames) // int(chunk_frames)) * int(chunk_frames)
    return [(start, min(start + step, n_frames)) for start in range(0, n_frames, step)]


_RUN_FILE = ".soma-run"  # in a partial store while tasks write into it: the run that may (not a zarr key)


def open_output(store_path) -> str:
    """Mark the partial store at `store_path` as written by tasks of this run -> the run's token, for the
    tasks (`output_array`). A task of an earlier run of the same output that still runs (its command was
    killed, or failed, while a worker had it) then finds another token and writes nothing into this run's
    store, which has the same partial path. `close_output` removes the mark before the store is committed."""
    import uuid

    token = uuid.uuid4().hex
    with open(os.path.join(store_path, _RUN_FILE), "w") as stream:
        stream.write(token)
    return token


def close_output(store_path) -> None:
    os.unlink(os.path.join(store_path, _RUN_FILE))


@dataclass(frozen=True)
class OutputTask:
    """What every task that writes its own chunks carries: frames [start, stop) of the input at `source`,
    written `chunk_frames` at a time (start is a multiple) into the partial store at `output` by the run
    `token` (open_output). A stage's task adds its own fields."""

    source: str
    output: str
    token: str
    start: int
    stop: int
    chunk_frames: int


def output_array(store_path: str, name: str, token: str):
    """Array `name` of the store being written at `store_path` (its partial path) by the run `token`
    (`open_output`), opened for writing by a task. The parent created it; a store removed meanwhile (the run
    failed), or one of another run, raises FileNotFoundError instead of receiving this task's chunks."""
    import zarr

    try:
        with open(os.path.join(store_path, _RUN_FILE)) as stream:
            current = stream.read()
    except FileNotFoundError:
        current = None
    if current != token or not os.path.isfile(os.path.join(store_path, name, "zarr.json")):
        raise FileNotFoundError(f"{store_path}: the store this task writes into is gone (its run ended)")
    return zarr.open_array(zarr.storage.LocalStore(store_path), path=name, mode="r+")


def scheduler_address(option: str | None) -> str | None:
    """The Dask scheduler to use: the option, else DASK_SCHEDULER_ADDRESS, else None (local)."""
    if option:
        return option
    value = os.environ.get(SCHEDULER_ENV, "").strip()
    return value or None


def runs_here(n_tasks: int, workers: int | None, scheduler: str | None) -> bool:
    """Whether run_tasks with these arguments calls the function in this process (no pool, no cluster)."""
    if scheduler or n_tasks == 0:
        return not scheduler
    count = default_workers(n_tasks) if workers is None else int(workers)
    return min(count, n_tasks) <= 1


def limit_threads() -> None:
    """One thread per worker process for OpenCV, BLAS/OpenMP and torch (once per process).

    OpenCV ignores OMP_NUM_THREADS but reads OPENCV_FOR_THREADS_NUM when it is imported; a cv2 or
    torch imported already is limited directly. Nothing is imported here (cv2 costs ~0.3 s, torch
    seconds, for tasks that may not need them).
    """
    global _threads_limited
    if _threads_limited:
        return
    for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM"):
        os.environ[variable] = "1"
    cv2 = sys.modules.get("cv2")
    if cv2 is not None:
        cv2.setNumThreads(1)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)
    _threads_limited = True


@contextlib.contextmanager
def one_opencv_thread():
    """OpenCV on one thread in this process for the block (imported before or during it), its thread count
    restored after (an OpenCV first imported in the block gets its default)."""
    saved = os.environ.get("OPENCV_FOR_THREADS_NUM")
    cv2 = sys.modules.get("cv2")
    before = cv2.getNumThreads() if cv2 is not None else -1  # -1: OpenCV's default
    os.environ["OPENCV_FOR_THREADS_NUM"] = "1"  # read when cv2 is imported
    if cv2 is not None:
        cv2.setNumThreads(1)
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop("OPENCV_FOR_THREADS_NUM", None)
        else:
            os.environ["OPENCV_FOR_THREADS_NUM"] = saved
        cv2 = sys.modules.get("cv2")
        if cv2 is not None:
            cv2.setNumThreads(before)


def _init_local_worker() -> None:
    from soma_cli.runtime.memory import limit_malloc_arenas

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    limit_malloc_arenas()
    limit_threads()


def _call_indexed(job):
    function, index, task = job
    return index, function(task)


def _call_single_threaded(function, task):
    limit_threads()
    return function(task)


def run_tasks(function: Callable, tasks: Sequence, *, workers: int | None = None,
              scheduler: str | None = None) -> Iterator[tuple[int, object]]:
    """Run `function(task)` for every task; yield (index into tasks, result) as each finishes.

    workers: local processes (None: default_workers(len(tasks))); scheduler: a Dask scheduler address
    (see scheduler_address; `workers` is then ignored). An exception raised by a task is raised here
    (the remaining tasks are cancelled). Closing the generator early, or Ctrl-C, stops the workers.
    """
    tasks = list(tasks)
    if not tasks:
        return
    if scheduler:
        yield from _run_dask(function, tasks, scheduler)
        return
    count = default_workers(len(tasks)) if workers is None else int(workers)
    if count < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    count = min(count, len(tasks))
    if count == 1:
        with one_opencv_thread() if workers is not None else contextlib.nullcontext():
            for index, task in enumerate(tasks):
                yield index, function(task)
        return
    yield from _run_local(function, tasks, count)


def _run_local(function, tasks, count):
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    pool = context.Pool(count, initializer=_init_local_worker)
    finished = False
    try:
        jobs = [(function, index, task) for index, task in enumerate(tasks)]
        for index, result in pool.imap_unordered(_call_indexed, jobs, chunksize=1):
            yield index, result
        finished = True
    finally:
        if finished:
            pool.close()
        else:
            pool.terminate()  # an error, Ctrl-C or an abandoned generator: stop the running tasks now
        pool.join()


def _run_dask(function, tasks, address):
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise InputError("--scheduler needs dask.distributed: pip install 'dask[distributed]'") from None
    try:
        client = Client(address, timeout="20s")
    except (OSError, TimeoutError) as error:
        raise InputError(f"cannot connect to the Dask scheduler at {address}: {error}") from None
    futures = []
    try:
        futures = client.map(_call_single_threaded, [function] * len(tasks), tasks, pure=False)
        position = {future.key: index for index, future in enumerate(futures)}
        for future in as_completed(futures):
            yield position[future.key], future.result()
    finally:
        for future in futures:
            future.cancel()
        client.close()
