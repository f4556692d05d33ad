"""Small files (JSON, TOML, YAML, BVH, images): reading with one-line errors (errors.read_error), the header
check of soma's JSON formats, and writing atomically (a reader never sees a half-written file, a crash leaves
the old one)."""

from __future__ import annotations

import contextlib
import json
import os
import uuid
from pathlib import Path

from soma_cli.errors import InputError, read_error, write_error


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
        raise write_error(path, error) from None
    except BaseException:
        _remove(temporary)
        raise


def _remove(path: Path) -> None:
    # on a read-only file system even the unlink of a file never created fails (EROFS, not ENOENT): that must
    # not replace the error being reported
    with contextlib.suppress(OSError):
        path.unlink(missing_ok=True)


def read_file_bytes(path: str | Path, what: str) -> bytes:
    """The bytes of `path`, `what` naming the file for the error lines ("an atlas image"): a missing file, a
    folder or an unreadable file -> one InputError line."""
    try:
        return Path(path).read_bytes()
    except OSError as error:
        raise read_error(path, error, what) from None


def read_text_file(path: str | Path, what: str, expected: str) -> str:
    """The text of `path` (UTF-8, a BOM allowed). For the error lines, `what` names the file ("an annotation
    JSON file") and `expected` its content ("annotation JSON"): a missing file, a folder, an unreadable or a
    binary file -> one InputError line."""
    data = read_file_bytes(path, what)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise read_error(path, error, what, expected) from None


class _NotFinite(ValueError):
    pass


def _refuse_constant(name: str):
    raise _NotFinite(name)


def parse_json(text: str, source, expected: str, *, finite: bool = False):
    """JSON `text` of file `source` -> the document; broken JSON -> one InputError line saying where and that
    `expected` ("suit JSON") was expected. finite: NaN and Infinity (which Python's json reads) refused."""
    try:
        return json.loads(text, parse_constant=_refuse_constant if finite else None)
    except _NotFinite as constant:
        raise InputError(f"{source}: {constant} is not a number soma accepts (all numbers must be finite)") from None
    except (ValueError, RecursionError) as error:
        raise read_error(source, error, expected) from None


def read_json_file(path: str | Path, what: str, expected: str, *, finite: bool = False):
    """`read_text_file` then `parse_json`."""
    return parse_json(read_text_file(path, what, expected), path, expected, finite=finite)


def check_header(document, source, name: str, version: int, what: str) -> dict:
    """The header of a soma JSON format: `document` must be an object with "format": `name` and an integer
    "version" from 1 to `version` (a newer one: upgrade soma). what: the file it should be ("a suit file"),
    for the messages. -> the document."""
    if not isinstance(document, dict):
        raise InputError(f'{source}: expected a JSON object with "format": "{name}" ({what}), '
                         f"got {describe_value(document)}")
    if "format" not in document:
        raise InputError(f'{source}: not {what} (no "format": "{name}" field)')
    if document["format"] != name:
        raise InputError(f'{source}: format is {describe_value(document["format"])}; expected "{name}" ({what})')
    found = document.get("version")
    if type(found) is not int:
        raise InputError(f'{source}: "version" must be the integer {version}, got {describe_value(found)}')
    if found > version:
        raise InputError(f"{source}: version {found} is newer than this soma reads ({version}); upgrade soma")
    if found < 1:
        raise InputError(f"{source}: version {found} is not a valid version (expected {version})")
    return document


def describe_value(value, limit: int = 60) -> str:
    """A short one-line rendering of a JSON value for an error message."""
    try:
        text = json.dumps(value, allow_nan=True, default=str)
    except (TypeError, ValueError, RecursionError):
        text = repr(value)
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
