"""Atomic file replacement: write a temporary file in the target's folder, then ``os.replace``."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

__all__ = ["atomic_write"]


def _umask_mode() -> int:
    umask = os.umask(0)  # reading the umask means setting it; restore at once
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_write(
    path: str | os.PathLike,
    mode: str = "wb",
    *,
    prefix: str | None = None,
    suffix: str = ".tmp",
    newline: str | None = None,
    fsync: bool = False,
    chmod: int | None = None,
) -> Iterator[IO]:
    """Open a temporary file next to ``path``; a clean exit moves it onto ``path``.

    Readers see the old file or the new one, never a partial one (``os.replace`` is atomic on
    POSIX and Windows); on an exception the temporary file is removed and ``path`` is untouched.
    The folder must exist. ``chmod`` sets the final mode; None gives what ``open()`` would
    (0666 minus the umask) instead of ``tempfile.mkstemp``'s private 0600. ``fsync`` flushes to
    disk before the rename.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}." if prefix is None else prefix, suffix=suffix, dir=path.parent)
    try:
        with os.fdopen(fd, mode, newline=newline) as fh:
            yield fh
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.chmod(tmp, _umask_mode() if chmod is None else chmod)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
