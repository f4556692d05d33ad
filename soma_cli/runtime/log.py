"""Logging and progress on stderr; stdout carries only manifests and reports."""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from dataclasses import dataclass


@dataclass
class Settings:
    quiet: bool = False
    verbose: bool = False
    debug: bool = False


settings = Settings()
_console = None


def console():
    """The stderr rich console (created on first use)."""
    global _console
    if _console is None:
        from rich.console import Console

        _console = Console(stderr=True, highlight=False, soft_wrap=True)
    return _console


def info(message: str) -> None:
    if not settings.quiet:
        console().print(message, markup=False)


def detail(message: str) -> None:
    """Shown with --verbose only."""
    if settings.verbose and not settings.quiet:
        console().print(message, markup=False)


def warn(message: str) -> None:
    """Warnings are shown even with --quiet: they say something may be wrong."""
    console().print(f"soma: warning: {message}", markup=False, style="yellow")


@contextmanager
def progress(description: str, total: float | None, unit: str = ""):
    """A rich progress bar on stderr; yields `advance(n=1)`.

    Hidden with --quiet or when SOMA_NO_PROGRESS is set (tests), and drawn only when stderr is a terminal
    (rich prints nothing live to a pipe), so logs of batch runs stay clean.
    """
    if settings.quiet or os.environ.get("SOMA_NO_PROGRESS") or not sys.stderr.isatty():
        yield lambda n=1: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn(unit),
               TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*columns, console=console(), transient=False) as bar:
        task = bar.add_task(description, total=total)
        yield lambda n=1: bar.advance(task, n)
