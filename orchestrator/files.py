"""Files a command writes for the user (a report): whole or not at all, and one clear error."""

from __future__ import annotations

import contextlib
import errno
import os
from pathlib import Path

from orchestrator.errors import BadInputError, OrchError

NO_ROOM = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT})
"""errors that say the disk (or the process's file-size limit) has no room: not the user's input"""


class WriteError(OrchError):
    """A file could not be written for want of room; nothing was left behind."""


def write_whole(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file beside it, checked and then renamed over it:
    a full disk or a crash never leaves a truncated `path`. Raises BadInputError for a path that
    cannot be a file, WriteError when there is no room."""
    if path.is_dir():
        raise BadInputError(f"cannot write {path}: it is a directory", hint="name a file in it")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if tmp.stat().st_size != len(data):
            raise OSError(errno.EIO, f"{tmp.stat().st_size} of {len(data)} bytes written")
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        reason = exc.strerror or str(exc)
        if exc.errno in NO_ROOM:
            raise WriteError(f"cannot write {path}: {reason}", hint="free some disk space") from None
        raise BadInputError(f"cannot write {path}: {reason}") from None
