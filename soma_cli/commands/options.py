"""Options shared by the commands that run their work in parallel (detect, triangulate, filter, residuals, eval).

One definition, so that `--workers` and `--scheduler` are spelled, defaulted and documented alike everywhere:
each call returns a fresh typer option whose help names the command's unit of work (`tasks`) and what a
cluster's workers must see at the same paths (`paths`). How the tasks run is soma_cli.runtime.parallel.
"""

from __future__ import annotations

import typer

from soma_cli.runtime.parallel import DEFAULT_WORKERS_RULE, SCHEDULER_ENV


def workers_option(tasks: str = "tasks"):
    """`--workers N` / `-j N`: local worker processes (None: DEFAULT_WORKERS_RULE)."""
    return typer.Option(
        None, "--workers", "-j", metavar="N", min=1, show_default=False,
        help=f"Local worker processes, each working on one of the {tasks} at a time. Default: "
             f"{DEFAULT_WORKERS_RULE.replace('tasks', tasks)}. 1 runs in this process, OpenCV on one thread "
             "(N workers: N cores). Ignored with --scheduler.")


def scheduler_option(tasks: str = "tasks", paths: str = "the inputs"):
    """`--scheduler ADDRESS` (environment: DASK_SCHEDULER_ADDRESS): run the tasks on a Dask cluster."""
    return typer.Option(
        None, "--scheduler", metavar="ADDRESS", envvar=SCHEDULER_ENV, show_default=False,
        help=f"Run the {tasks} on the Dask cluster of this scheduler (tcp://HOST:PORT) instead of local "
             f"processes; its workers need soma installed (the same version) and {paths} at the same paths.")
