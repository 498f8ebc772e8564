"""Running an experiment's scheduler in this process (`--wait`, `orch select`, the API's wait=True),
with its log lines in a file under the log directory as a detached scheduler's are."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

from orchestrator.settings import Settings

if TYPE_CHECKING:
    from db.session import Database
    from orchestrator.scheduler.display import Display


def run_attached(
    database: Database,
    settings: Settings,
    name: str,
    *,
    display: Display | None = None,
    train_cpus: int = 1,
    backend: object | None = None,
) -> tuple[str, Path]:
    """Run the experiment's scheduler in this process until the experiment ends: its status, and the
    log file under the log directory that holds its log lines (as a detached scheduler's does)."""
    from orchestrator.scheduler.daemon import log_file_for
    from orchestrator.scheduler.loop import Scheduler
    from orchestrator.scheduler.registry import hooks_for

    log_path = log_file_for(settings, name)
    with _AlsoToFile(log_path):
        status = Scheduler(
            database,
            settings,
            name,
            display=display,
            train_cpus=train_cpus,
            hooks=hooks_for(database, name),
            log_path=str(log_path),
            backend=backend,  # type: ignore[arg-type]
        ).run()
    return status, log_path


class _AlsoToFile:
    """While it is entered, orch's log records (INFO and up) also go to the file at `path`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.logger = logging.getLogger("orch")
        self.handler: logging.Handler | None = None
        self.level = self.logger.level

    def __enter__(self) -> None:
        self.handler = logging.FileHandler(self.path, encoding="utf-8")
        self.handler.setLevel(logging.INFO)
        self.handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        self.logger.addHandler(self.handler)
        if self.logger.getEffectiveLevel() > logging.INFO:
            self.logger.setLevel(logging.INFO)

    def __exit__(self, *exc: object) -> None:
        if self.handler is not None:
            self.logger.removeHandler(self.handler)
            self.handler.close()
        self.logger.setLevel(self.level)
