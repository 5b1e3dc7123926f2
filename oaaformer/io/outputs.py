"""Output locations checked before any work: a run that fails to write its result only after
minutes of computing has wasted them (e.g. ``--out /proc/T.txt``)."""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

__all__ = ["OutputLocationError", "check_writable_dir"]


class OutputLocationError(OSError):
    """An output folder that cannot be created or written."""


def check_writable_dir(folder: str | os.PathLike, what: str, create: bool = False, may_create: bool = False) -> Path:
    """Make sure files can be created in ``folder``.

    ``create`` makes the folder (parents included) first; ``may_create`` accepts a missing folder
    whose nearest existing ancestor is writable (the writer will create it later) and creates
    nothing. Writes and removes an empty probe file (hidden), since permission bits alone do not
    tell (read-only mounts, ``/proc``, root).

    Raises:
        OutputLocationError: one line naming ``what`` and the folder.
    """
    folder = Path(folder)
    if create:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputLocationError(f"{what}: cannot create folder {str(folder)!r} ({exc.strerror or exc})") from None
    if not folder.exists() and may_create:
        ancestor = folder
        while not ancestor.exists() and ancestor != ancestor.parent:
            ancestor = ancestor.parent
        if not ancestor.is_dir():
            raise OutputLocationError(
                f"{what}: cannot create folder {str(folder)!r} ({str(ancestor)!r} is not a folder)"
            )
        _probe(ancestor, f"{what}: cannot create folder {str(folder)!r} in {str(ancestor)!r}")
        return folder
    if not folder.exists():
        raise OutputLocationError(f"{what}: folder {str(folder)!r} does not exist")
    if not folder.is_dir():
        raise OutputLocationError(f"{what}: {str(folder)!r} is not a folder")
    _probe(folder, f"{what}: cannot write in folder {str(folder)!r}")
    return folder


def _probe(folder: Path, message: str) -> None:
    try:
        fd, probe = tempfile.mkstemp(prefix=".oaaformer-write-probe.", suffix=".tmp", dir=folder)
    except OSError as exc:
        # ENOENT on a folder that exists: a pseudo file system (/proc) that takes no new files
        reason = "it accepts no new files" if exc.errno == errno.ENOENT else (exc.strerror or str(exc))
        raise OutputLocationError(f"{message} ({reason})") from None
    os.close(fd)
    os.unlink(probe)
