"""The experiment's evaluations as the event loop counts them: the progress it shows, and the failures
that make the experiment's final status "failed"."""

from __future__ import annotations

from dataclasses import dataclass

from orchestrator.scheduler.outcomes import EvalCounts


@dataclass
class EvalTally:
    done: int = 0
    """evaluations recorded, whatever their status"""
    total: int = 0
    """evaluations known to this scheduler: recorded, queued or asked for"""
    expected: int = 0
    """the evaluations the experiment's runs and targets make (the database's count)"""
    failed: int = 0
    """evaluations of the experiment's own protocol whose job failed: `orch resume` retries them"""
    unloadable: int = 0
    """evaluations recorded as failed: their snapshot could not be loaded"""

    def start_from(self, counts: EvalCounts, queued: int) -> None:
        """The counts of an experiment just loaded, with `queued` evaluations waiting."""
        self.done = counts.done
        self.total = counts.done + queued
        self.expected = counts.expected

    def shown(self) -> tuple[int, int]:
        """(done, total) for the display: the total is what is known or expected, whichever is more."""
        return self.done, max(self.total, self.expected)

    def failing(self) -> bool:
        """Whether an evaluation failed: the experiment then ends "failed"."""
        return bool(self.failed or self.unloadable)

    def problems(self, experiment: str) -> list[str]:
        """One line per kind of failure, for the end of the experiment."""
        lines = []
        if self.failed:
            lines.append(
                f"{self.failed} evaluations failed (see above); `orch resume {experiment}` retries them"
            )
        if self.unloadable:
            lines.append(f"{self.unloadable} evaluations failed: their snapshots could not be loaded")
        return lines
