"""The filesystems behind the snapshot store: fsspec's, with S3 settings from the environment and, for
remote stores, every call retried with backoff while the store is unreachable.

S3 (``s3://bucket/prefix``, through s3fs): credentials and region come from the usual AWS variables
(``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_SESSION_TOKEN``, ``AWS_DEFAULT_REGION``,
``AWS_PROFILE``, instance roles); ``ORCH_S3_ENDPOINT_URL`` points at an S3-compatible server (MinIO,
Ceph, moto). Every node that trains or evaluates needs the same variables.
"""

from __future__ import annotations

import io
import logging
import os
import random
import time
from collections.abc import Callable
from typing import Any, TypeVar

import fsspec

log = logging.getLogger("orch.store")

ENDPOINT_ENV = "ORCH_S3_ENDPOINT_URL"
RETRY_ENV = "ORCH_STORE_RETRY_S"
DEFAULT_RETRY_S = 300.0
"""how long a remote store may stay unreachable before a job's store call gives up"""
LOCAL_PROTOCOLS = {"file", "local", "memory"}

T = TypeVar("T")

_PERMANENT = (FileNotFoundError, FileExistsError, PermissionError, IsADirectoryError, NotADirectoryError)
_TRANSIENT_NAMES = {
    "EndpointConnectionError",
    "ConnectionClosedError",
    "ConnectTimeoutError",
    "ReadTimeoutError",
    "ProxyConnectionError",
    "ClientConnectorError",
    "ClientOSError",
    "ServerDisconnectedError",
    "ServerTimeoutError",
}


def storage_options(protocol: str) -> dict[str, Any]:
    """fsspec options for `protocol` from the environment."""
    if protocol in ("s3", "s3a"):
        options: dict[str, Any] = {"use_listings_cache": False}  # other nodes write too
        endpoint = os.environ.get(ENDPOINT_ENV)
        if endpoint:
            options["endpoint_url"] = endpoint
        return options
    return {}


def open_filesystem(url: str) -> tuple[Any, str]:
    """(filesystem, path) for an fsspec URL; remote filesystems retry unreachable-store errors."""
    protocol = url.split("://", 1)[0] if "://" in url else "file"
    fs, path = fsspec.core.url_to_fs(url, **storage_options(protocol))
    if protocol in LOCAL_PROTOCOLS:
        return fs, path
    return RetryingFileSystem(fs, float(os.environ.get(RETRY_ENV) or DEFAULT_RETRY_S)), path


def is_transient(exc: BaseException) -> bool:
    """Whether `exc` says the store could not be reached (worth retrying), not that the request failed."""
    if isinstance(exc, _PERMANENT):
        return False
    if any(cls.__name__ in _TRANSIENT_NAMES for cls in type(exc).__mro__):
        return True
    return isinstance(exc, (ConnectionError, TimeoutError))


def retrying(fn: Callable[[], T], what: str, patience_s: float) -> T:
    """fn(), retried with jittered exponential backoff (0.5 s doubling, at most 15 s) for `patience_s`."""
    deadline = time.monotonic() + patience_s
    delay = 0.5
    while True:
        try:
            return fn()
        except Exception as exc:
            if not is_transient(exc):
                raise
            if time.monotonic() + delay > deadline:
                raise StoreUnreachable(f"store unreachable for {patience_s:g}s ({what}): {exc}") from exc
            log.warning(
                "store unreachable (%s: %s); retrying %s in %.1fs", type(exc).__name__, exc, what, delay
            )
            time.sleep(delay * random.uniform(0.8, 1.2))
            delay = min(delay * 2, 15.0)


class StoreError(Exception):
    """A snapshot could not be written or read (db.store re-exports it)."""


class StoreUnreachable(StoreError, ConnectionError):
    """The store could not be reached for as long as the retries waited (ORCH_STORE_RETRY_S)."""


class RetryingFileSystem:
    """An fsspec filesystem whose calls are retried while the store is unreachable.

    Files are whole objects here: ``open(path, "rb")`` reads the object in one retried call and
    ``open(path, "wb")`` writes it in one retried call when the file is closed.
    """

    def __init__(self, fs: Any, patience_s: float) -> None:
        self._fs = fs
        self._patience_s = patience_s
        self.protocol = fs.protocol

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._fs, name)
        if not callable(attr):
            return attr

        def call(*args: Any, **kwargs: Any) -> Any:
            return retrying(lambda: attr(*args, **kwargs), f"{name}{args[:1]}", self._patience_s)

        return call

    def open(self, path: str, mode: str = "rb", **kwargs: Any) -> Any:
        if mode == "rb":
            data = retrying(lambda: self._fs.cat_file(path), f"read {path}", self._patience_s)
            return io.BytesIO(data)
        if mode == "wb":
            return _WriteOnClose(self, path)
        raise ValueError(f"RetryingFileSystem.open: mode {mode!r} (only rb and wb)")

    def mv(self, source: str, target: str, **kwargs: Any) -> None:
        def move() -> None:
            if not self._fs.exists(source) and self._fs.exists(target):
                return  # an earlier try moved it and the answer was lost
            self._fs.mv(source, target, **kwargs)

        retrying(move, f"move {source}", self._patience_s)


class _WriteOnClose(io.BytesIO):
    def __init__(self, fs: RetryingFileSystem, path: str) -> None:
        super().__init__()
        self._target_fs = fs
        self._path = path

    def close(self) -> None:
        if not self.closed:
            data = self.getvalue()
            super().close()
            self._target_fs.pipe_file(self._path, data)
