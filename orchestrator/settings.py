"""Where things are: flags, then environment variables, then the embedded defaults."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

DEFAULT_DB_URL = "sqlite:///orch.db"
DEFAULT_STORE_URL = "file://./orch-store"
DEFAULT_LOG_DIR = "orch-logs"


@dataclass(frozen=True)
class Settings:
    db_url: str
    store_url: str
    ray_address: str | None
    log_dir: Path

    @classmethod
    def resolve(
        cls,
        db_url: str | None = None,
        store_url: str | None = None,
        ray_address: str | None = None,
    ) -> Settings:
        store = store_url or os.environ.get("ORCH_STORE_URL") or DEFAULT_STORE_URL
        return cls(
            db_url=_absolute_sqlite(db_url or os.environ.get("ORCH_DB_URL") or DEFAULT_DB_URL),
            store_url=_absolute_file_url(store),
            ray_address=ray_address or os.environ.get("RAY_ADDRESS") or None,
            log_dir=Path(os.environ.get("ORCH_LOG_DIR") or DEFAULT_LOG_DIR).resolve(),
        )


def _absolute_sqlite(url: str) -> str:
    """A relative SQLite path is made absolute so a detached scheduler finds the same file."""
    prefix = "sqlite:///"
    if url.startswith(prefix) and not url.startswith(prefix + "/") and ":memory:" not in url:
        return prefix + str(Path(url[len(prefix) :]).resolve())
    return url


def _absolute_file_url(url: str) -> str:
    prefix = "file://"
    if url.startswith(prefix) and not url.startswith(prefix + "/"):
        return prefix + str(Path(url[len(prefix) :]).resolve())
    if "://" not in url:
        return prefix + str(Path(url).resolve())
    return url
