"""Where things are: flags, then environment variables, then the project found from the working directory.

A project is a directory holding ``orch.db`` (the results database), ``orch-store/`` (snapshots) and
``orch-logs/`` (scheduler logs, and TensorBoard event files in ``orch-logs/tb/``). Like git with
``.git``, orch looks for ``orch.db`` in the working directory and then in each parent; the first one
found is the project. With none found, the working directory is the project: ``orch submit`` creates
``orch.db`` there, and commands that only read say that there is no database and where they looked.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

DB_FILE = "orch.db"
STORE_DIR = "orch-store"
LOG_DIR = "orch-logs"
TENSORBOARD_DIR = "tb"
"""the log directory's folder of TensorBoard event files: one folder per experiment, one per run in it"""
DEFAULT_DB_URL = f"sqlite:///{DB_FILE}"
DEFAULT_STORE_URL = f"file://./{STORE_DIR}"
DEFAULT_LOG_DIR = LOG_DIR

SQLITE_PREFIX = "sqlite:///"
OFF = frozenset({"0", "false", "no", "off"})
"""values of a switch variable (ORCH_TENSORBOARD) that turn it off"""


@dataclass(frozen=True)
class Settings:
    db_url: str
    store_url: str
    ray_address: str | None
    log_dir: Path
    db_origin: str = "flag"
    """where db_url came from: "--db", "ORCH_DB_URL", "project" (an orch.db found walking up from the
    working directory) or "new" (no orch.db found: the working directory's, not created yet)"""
    tensorboard: bool = True
    """whether schedulers write TensorBoard event files (ORCH_TENSORBOARD=0 turns them off)"""

    @classmethod
    def resolve(
        cls,
        db_url: str | None = None,
        store_url: str | None = None,
        ray_address: str | None = None,
        *,
        cwd: Path | None = None,
    ) -> Settings:
        here = (cwd or Path.cwd()).resolve()
        project = find_project(here)
        root = project or here
        if db_url:
            url, origin = db_url, "--db"
        elif os.environ.get("ORCH_DB_URL"):
            url, origin = os.environ["ORCH_DB_URL"], "ORCH_DB_URL"
        else:
            url, origin = SQLITE_PREFIX + str(root / DB_FILE), "project" if project else "new"
        store = store_url or os.environ.get("ORCH_STORE_URL") or f"file://{root / STORE_DIR}"
        log_dir = Path(os.environ["ORCH_LOG_DIR"]) if os.environ.get("ORCH_LOG_DIR") else root / LOG_DIR
        return cls(
            db_url=_absolute_sqlite(url),
            store_url=_absolute_file_url(store),
            ray_address=ray_address or os.environ.get("RAY_ADDRESS") or None,
            log_dir=log_dir.resolve(),
            db_origin=origin,
            tensorboard=os.environ.get("ORCH_TENSORBOARD", "1").strip().lower() not in OFF,
        )

    @property
    def tensorboard_dir(self) -> Path | None:
        """Where schedulers write TensorBoard event files, `<log dir>/tb`; None when they are off."""
        return self.log_dir / TENSORBOARD_DIR if self.tensorboard else None

    @property
    def sqlite_path(self) -> Path | None:
        """The file of a SQLite database URL; None for other databases and in-memory ones."""
        if not self.db_url.startswith(SQLITE_PREFIX) or ":memory:" in self.db_url:
            return None
        return Path(self.db_url[len(SQLITE_PREFIX) :].split("?", 1)[0])

    def database_exists(self) -> bool:
        """Whether there is a database to read (a server database is taken to exist: connecting says)."""
        path = self.sqlite_path
        if self.db_url.startswith("sqlite") and ":memory:" in self.db_url:
            return False
        return path is None or path.is_file()

    def where(self) -> str:
        """The database URL and how it was chosen, for messages."""
        origin = {
            "--db": "from --db",
            "ORCH_DB_URL": "from $ORCH_DB_URL",
            "project": "found from the working directory",
            "new": "no orch.db in the working directory or its parents",
        }[self.db_origin]
        return f"{self.db_url} ({origin})"


def find_project(start: Path) -> Path | None:
    """The nearest directory, from `start` up to the filesystem root, that holds an orch.db."""
    for directory in (start, *start.parents):
        if (directory / DB_FILE).is_file():
            return directory
    return None


def _absolute_sqlite(url: str) -> str:
    """A relative SQLite path is made absolute so a detached scheduler finds the same file."""
    if url.startswith(SQLITE_PREFIX) and not url.startswith(SQLITE_PREFIX + "/") and ":memory:" not in url:
        return SQLITE_PREFIX + str(Path(url[len(SQLITE_PREFIX) :]).resolve())
    return url


def _absolute_file_url(url: str) -> str:
    prefix = "file://"
    if url.startswith(prefix) and not url.startswith(prefix + "/"):
        return prefix + str(Path(url[len(prefix) :]).resolve())
    if "://" not in url:
        return prefix + str(Path(url).resolve())
    return url
