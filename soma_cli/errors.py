"""Errors that end a command with one clear line on stderr.

`InputError` (exit 2) is the user's to fix: a bad file, a bad option, a missing input.
`ComputeError` (exit 1) is a failure inside the computation on valid input.
Anything else that escapes a command is a bug: exit 1 with a one-line summary, traceback under --debug.
"""

from __future__ import annotations

import errno
import json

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


def read_error(source, error: BaseException, what: str, expected: str | None = None) -> InputError:
    """The one line for a file that could not be read, decoded as text or parsed as JSON.

    error: the OSError, UnicodeDecodeError, json.JSONDecodeError, ValueError (a JSON integer of over 4300
    digits) or RecursionError (JSON nested too deeply) raised; what: the file it should be ("a suit file");
    expected: its content ("suit JSON"; default `what`). Every reader of soma's files turns these errors into
    messages here (formats.textfile's readers, the model's files: model/ cannot import formats/), so a file's
    trouble reads the same whichever command met it."""
    expected = expected or what
    if isinstance(error, FileNotFoundError):
        return InputError(f"{source}: no such file (expected {what})")
    if isinstance(error, IsADirectoryError):
        return InputError(f"{source}: is a directory, not {what}")
    if isinstance(error, OSError):
        return InputError(f"{source}: cannot read: {error.strerror or error}")
    if isinstance(error, UnicodeDecodeError):
        return InputError(f"{source}: not a text file (expected {expected})")
    if isinstance(error, json.JSONDecodeError):
        return InputError(f"{source}:{error.lineno}: not valid JSON: {error.msg} (column {error.colno}); "
                          f"expected {expected}")
    if isinstance(error, RecursionError):
        return InputError(f"{source}: JSON nested too deeply; expected {expected}")
    return InputError(f"{source}: not valid JSON: {' '.join(str(error).split())[:120]}; expected {expected}")


_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
_REFUSED = (errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR, errno.ENOENT)


def write_error(path, error: OSError) -> InputError:
    """The one line for a file that could not be written (formats.textfile's atomic writes, the model's files),
    with what to do for a full disk and for a place this user may not write."""
    line = f"{path}: cannot write: {error.strerror or error}"
    if error.errno in _FULL:
        return InputError(f"{line}; free space or choose another output")
    if error.errno in _REFUSED:
        return InputError(f"{line}; choose an output where this user may write")
    return InputError(line)
