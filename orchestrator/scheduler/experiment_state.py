"""What the event loop knows of its experiment, as loaded (and its run labels as polled): its
evaluation protocol, its own targets, its runs' labels, and whether it was cancelled before it started.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from orchestrator.grid.spec import Budget, EvaluateSpec
from orchestrator.scheduler.outcomes import LoadedExperiment


@dataclass
class ExperimentState:
    evaluate: EvaluateSpec = field(default_factory=EvaluateSpec)
    """the experiment's evaluation protocol (episodes, steps, batch size, ...)"""
    cancelled: bool = False
    """cancelled when loaded: the scheduler then starts nothing"""
    labels: dict[int, str] = field(default_factory=dict)
    """each run's label, as `Control.run_label` and the display show it"""
    targets: list[tuple[int, str]] = field(default_factory=list)
    """(target_env_id, name) of the experiment's own targets: every new snapshot is evaluated on each"""

    def take(self, loaded: LoadedExperiment) -> None:
        """What the experiment was loaded with (its labels and targets only when not cancelled)."""
        self.evaluate = loaded.evaluate
        self.cancelled = loaded.cancelled
        if not self.cancelled:
            self.labels = dict(loaded.labels)
            self.targets = list(loaded.targets)

    def protocol(self) -> Budget:
        """The budget of the experiment's own evaluations."""
        return self.evaluate.protocol

    def label(self, run_id: int, fallback: str | None = None) -> str:
        """The run's label; `fallback` (else "run <id>") for a run not labelled."""
        return self.labels.get(run_id, f"run {run_id}" if fallback is None else fallback)
