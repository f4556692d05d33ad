"""Writing small files atomically: a reader never sees a half-written file, a crash leaves the old one."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

from soma_cli.errors import InputError


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write `text` to a unique hidden temporary beside `path`, then rename it over `path`.
    An OSError (full disk, no permission) becomes one InputError line; the temporary never stays."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.partial")
    try:
        with open(temporary, "x", encoding="utf-8") as stream:
            stream.write(text)
        os.replace(temporary, path)
    except OSError as error:
        temporary.unlink(missing_ok=True)
        raise InputError(f"{path}: cannot write: {error.strerror or error}") from None
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
