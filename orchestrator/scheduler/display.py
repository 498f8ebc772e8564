"""What the scheduler reports as it goes: progress bars when attached, log lines when detached."""

from __future__ import annotations

import logging
from typing import Protocol

log = logging.getLogger("orch.scheduler")


class Display(Protocol):
    """What the scheduler reports as it goes; the attached CLI draws progress bars from it."""

    def run_started(self, run_id: int, label: str, done: int, total: int) -> None: ...
    def run_progress(self, run_id: int, done: int) -> None: ...
    def run_ended(self, run_id: int, status: str) -> None: ...
    def evaluations(self, done: int, total: int) -> None: ...
    def message(self, text: str) -> None: ...


class LogDisplay:
    """Progress as log lines, for a detached scheduler."""

    def run_started(self, run_id: int, label: str, done: int, total: int) -> None:
        log.info("run %d (%s) started at iteration %d/%d", run_id, label, done, total)

    def run_progress(self, run_id: int, done: int) -> None:
        log.debug("run %d iteration %d", run_id, done)

    def run_ended(self, run_id: int, status: str) -> None:
        log.info("run %d %s", run_id, status)

    def evaluations(self, done: int, total: int) -> None:
        log.debug("evaluations %d/%d", done, total)

    def message(self, text: str) -> None:
        log.info("%s", text)
