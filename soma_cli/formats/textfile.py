"""Small text files (JSON, TOML, YAML): reading with one-line errors, writing atomically (a reader never sees
a half-written file, a crash leaves the old one)."""

from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path

from soma_cli.errors import InputError


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write `text` (UTF-8) to `path` atomically: `write_bytes_atomic`."""
    write_bytes_atomic(path, text.encode("utf-8"))


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write `data` to a unique hidden temporary beside `path`, then rename it over `path`.
    An OSError (full disk, no permission) becomes one InputError line; the temporary never stays."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.partial")
    try:
        with open(temporary, "xb") as stream:
            stream.write(data)
        os.replace(temporary, path)
    except OSError as error:
        _remove(temporary)
        raise InputError(f"{path}: cannot write: {error.strerror or error}") from None
    except BaseException:
        _remove(temporary)
        raise


def _remove(path: Path) -> None:
    # on a read-only file system even the unlink of a file never created fails (EROFS, not ENOENT): that must
    # not replace the error being reported
    with contextlib.suppress(OSError):
        path.unlink(missing_ok=True)


def read_text_file(path: str | Path, what: str, expected: str) -> str:
    """The text of `path` (UTF-8, a BOM allowed). For the error lines, `what` names the file ("an annotation
    JSON file") and `expected` its content ("annotation JSON"): a missing file, a folder, an unreadable or a
    binary file -> one InputError line."""
    source = str(path)
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(f"{source}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{source}: is a directory, not {what}") from None
    except OSError as error:
        raise InputError(f"{source}: cannot read: {error.strerror or error}") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{source}: not a text file (expected {expected})") from None
