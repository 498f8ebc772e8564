"""Builders tests share: put here what more than one test module needs, instead of importing another
test module's helpers."""

from __future__ import annotations

import contextlib
import resource
import signal
from collections.abc import Iterator
from typing import Any


@contextlib.contextmanager
def no_room_past(limit: int) -> Iterator[None]:
    """Writes of this process and its children fail past `limit` bytes a file, until the block ends."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of the signal
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)


class Quiet:
    """A scheduler display that shows nothing: every call is accepted and ignored."""

    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None
