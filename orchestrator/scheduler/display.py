"""What the scheduler reports as it goes: progress bars when attached, log lines when detached (and
every training iteration as a log line, `iteration_line`)."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:  # annotations only
    from workers.jobs import IterationResult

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


def iteration_line(run_id: int, total: int, result: IterationResult) -> str:
    """One training iteration as a log line: its return, losses and speed (as SB3 prints them)."""
    m = result.metrics
    parts = [f"run {run_id} iteration {result.iteration}/{total}"]
    if result.phase != "protagonist":
        parts.append(f"({result.phase})")
    for key, name, fmt in (
        ("train_return", "return", ".1f"),
        ("policy_loss", "policy_loss", ".4g"),
        ("value_loss", "value_loss", ".4g"),
        ("entropy", "entropy", ".3g"),
        ("approx_kl", "approx_kl", ".3g"),
        ("steps_per_s", "steps/s", ".0f"),
    ):
        value = m.get(key)
        if isinstance(value, (int, float)):
            parts.append(f"{name} {value:{fmt}}")
    return " ".join(parts)
