"""An output folder written atomically: files go into a hidden partial folder beside it, which is renamed
into place when everything is written, so an interrupted run never leaves a folder that looks finished.

    with OutputFolder(out, force=force) as folder:
        write(folder.partial / "frame_000000.obj")
    # here `out` exists, complete

The same conventions as stores (`soma_cli.formats.store`): the partial folder is `.NAME.partial`, an
exclusive lock `.NAME.lock` keeps two soma processes from writing one output, an existing output is
replaced only with force (renamed aside, the new one renamed in, the old one deleted), and a failure or
Ctrl-C removes the partial folder.
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

from soma_cli.errors import InputError
from soma_cli.formats.store import _WRITE_ERRNOS, Lock, check_output_parent, partial_path


class OutputFolder:
    def __init__(self, path, *, force: bool):
        self.path = Path(path)
        self.partial = partial_path(self.path)
        if self.path.exists() and not force:
            raise InputError(f"{self.path}: output exists; pass --force to replace it, or choose another -o")
        if self.path.exists() and not self.path.is_dir():
            raise InputError(f"{self.path}: exists and is not a folder; choose another -o")
        check_output_parent(self.path)
        self.lock = Lock(self.path)

    def __enter__(self) -> "OutputFolder":
        self.lock.acquire()
        try:
            if self.partial.exists():
                shutil.rmtree(self.partial)
            self.partial.mkdir()
        except OSError as error:
            self.lock.release()
            raise InputError(f"{self.path}: cannot write: {error.strerror or error}; choose an output where "
                             "this user may write") from None
        except BaseException:
            self.lock.release()
            raise
        return self

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                self._commit()
            else:
                shutil.rmtree(self.partial, ignore_errors=True)
        except BaseException:
            shutil.rmtree(self.partial, ignore_errors=True)
            raise
        finally:
            self.lock.release()
        if isinstance(exc, OSError) and exc.errno in _WRITE_ERRNOS:
            # a full disk or a folder turned read-only midway is the user's to fix: one line naming the output
            raise InputError(f"{self.path}: cannot write: {exc.strerror or exc}; nothing was left behind; free "
                             "space or choose an output where this user may write") from exc
        return False

    def _commit(self) -> None:
        if self.path.exists():
            aside = self.path.parent / f".{self.path.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(self.path, aside)
            os.rename(self.partial, self.path)
            shutil.rmtree(aside, ignore_errors=True)
        else:
            os.rename(self.partial, self.path)
