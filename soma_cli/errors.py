"""Errors that end a command with one clear line on stderr.

`InputError` (exit 2) is the user's to fix: a bad file, a bad option, a missing input.
`ComputeError` (exit 1) is a failure inside the computation on valid input.
Anything else that escapes a command is a bug: exit 1 with a one-line summary, traceback under --debug.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_COMPUTE = 1
EXIT_INPUT = 2
EXIT_INTERRUPTED = 130


class SomaError(Exception):
    """Base class: `str(err)` is the whole message the user sees (one line)."""

    exit_code = EXIT_COMPUTE

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class InputError(SomaError):
    """Bad usage or bad input: name the file, say what is wrong and what to do."""

    exit_code = EXIT_INPUT


class ComputeError(SomaError):
    """The computation failed on input that was valid."""

    exit_code = EXIT_COMPUTE
