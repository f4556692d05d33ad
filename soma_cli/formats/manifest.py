"""The pipe protocol: one JSON manifest line on stdout per written result; inputs taken from stdin.

A manifest line is a JSON object with at least `kind` and `path`. A command whose input argument is
omitted reads the manifest lines on stdin and takes the last one of the kind it needs (all of them for
commands that take several inputs). With stdin a terminal and no argument, that is a usage error.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Iterable

from soma_cli.errors import InputError

MAX_MANIFEST_BYTES = 16 * 1024 * 1024  # a manifest stream is small; refuse to slurp an accidental binary pipe


def emit(kind: str, path: str | Path, **summary) -> dict:
    """Print one manifest line on stdout (flushed, so the next command in a pipe can start)."""
    record = {"kind": kind, "path": str(path), **summary}
    sys.stdout.write(json.dumps(record, separators=(", ", ": "), default=_json_default) + "\n")
    sys.stdout.flush()
    return record


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


_stdin_cache: list[dict] | None = None


def read_stdin_manifests(stream=None) -> list[dict]:
    """All manifest records on stdin, in order. Read once per process; the result is cached.

    Raises InputError for a terminal stdin, a non-JSON line (with its line number) or an oversized stream.
    """
    global _stdin_cache
    if _stdin_cache is not None and stream is None:
        return _stdin_cache
    stream = sys.stdin if stream is None else stream
    if stream is None or stream.isatty():
        raise InputError("no input given: pass it as an argument, or pipe the output of another soma command")
    text = stream.read(MAX_MANIFEST_BYTES + 1)
    if len(text) > MAX_MANIFEST_BYTES:
        raise InputError("stdin: more than 16 MiB of manifest lines; pass inputs as arguments instead")
    records = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        try:
            record = json.loads(line)
        except (ValueError, RecursionError):  # not JSON, an integer of over 4300 digits, nesting too deep
            raise InputError(f"stdin line {number}: not a JSON manifest line ({line[:60]!r}); "
                             "pipe the output of a soma command, or pass the input as an argument") from None
        if not isinstance(record, dict) or not isinstance(record.get("kind"), str) \
                or not isinstance(record.get("path"), str):
            raise InputError(f"stdin line {number}: a manifest line needs string fields 'kind' and 'path'")
        records.append(record)
    _stdin_cache = records
    return records


def input_path(arg: str | Path | None, kinds: str | Iterable[str], what: str) -> Path:
    """The input path: `arg` when given, else the last manifest of one of `kinds` on stdin."""
    if arg is not None:
        return Path(arg)
    kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    records = [r for r in read_stdin_manifests() if r["kind"] in kinds]
    if not records:
        raise InputError(f"no {what} given: stdin has no manifest line of kind {' or '.join(map(repr, kinds))}; "
                         f"pass the {what} as an argument")
    return Path(records[-1]["path"])


def input_paths(args: list | None, kinds: str | Iterable[str], what: str) -> list[Path]:
    """Several inputs: `args` when given, else every manifest of one of `kinds` on stdin."""
    if args:
        return [Path(a) for a in args]
    kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    records = [r for r in read_stdin_manifests() if r["kind"] in kinds]
    if not records:
        raise InputError(f"no {what} given: stdin has no manifest line of kind {' or '.join(map(repr, kinds))}; "
                         f"pass the {what} as arguments")
    return [Path(r["path"]) for r in records]


def default_output(source: str | Path, kind: str, *, strip_kinds: Iterable[str] = ()) -> Path:
    """Output path derived from an input: `videos/` -> `videos.detections.zarr`,
    `shot.detections.zarr` -> `shot.tracks.zarr` (a known `.KIND.zarr` suffix is replaced)."""
    source = Path(str(source).rstrip("/"))
    name = source.name
    for k in (*strip_kinds, "detections", "tracks", "canonical", "residuals", "predictions", "truth"):
        if name.endswith(f".{k}.zarr"):
            name = name[: -len(f".{k}.zarr")]
            break
    else:
        if name.endswith(".zarr"):
            name = name[: -len(".zarr")]
        elif source.suffix and not source.is_dir():
            name = source.stem
    return source.with_name(f"{name}.{kind}.zarr")
