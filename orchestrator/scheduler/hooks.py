"""Hooks: code the scheduler calls in its own process as it goes (a tuner adding trials, a pruner).

A hook changes the experiment only through the `SchedulerControl` it is handed: its calls are the
scheduler's recorder's transactions, each fenced by the scheduler's lease (`db.writes.fenced`), and
`ctl.write()` is one for a hook's own rows. So once another scheduler has taken the experiment over, a
hook of the old one writes nothing. The scheduler keeps running while any hook says it has more work
(`finished()` is False), even with no job in flight. A hook may also only watch what is recorded:
`orchestrator.scheduler.tensorboard` writes it as TensorBoard event files.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from sqlalchemy.orm import Session


@dataclass(frozen=True)
class EvaluationRecord:
    """One evaluation, as committed."""

    evaluation_id: int
    snapshot_id: int
    run_id: int
    iteration: int
    target: str
    purpose: str
    """"protocol" for the experiment's own evaluations, else the request's purpose ("validation", ...)"""
    episodes: int
    """the budget's episodes (seeded streams)"""
    steps_per_seed: int
    deterministic: bool
    mean_return: float | None
    request_id: int | None
    """the evaluation request it answers; None for the experiment's own protocol"""
    timesteps: int | None = None
    """the snapshot's env steps"""


@dataclass(frozen=True)
class IterationRecord:
    """One phase of a training iteration, as committed to `train_metrics`."""

    run_id: int
    iteration: int
    phase: str
    """"protagonist", or "adversary" for the RARL family's adversary update"""
    timesteps: int
    """env steps trained so far"""
    metrics: Mapping[str, float | None]
    """every metric recorded (the columns and `extra_json`): None where it is not finite"""


class SchedulerControl(Protocol):
    """What a hook may ask of the scheduler; each call is one transaction of the scheduler's recorder."""

    @property
    def experiment(self) -> str: ...

    def run_label(self, run_id: int) -> str:
        """The run as the scheduler shows it: its configuration's label and seed ("ppo clip=0.1 seed=0")."""
        ...

    def write(self) -> AbstractContextManager[Session]:
        """A transaction for the hook's own rows, fenced by the scheduler's lease: LeaseLostError, and
        nothing written, once another scheduler has the experiment."""
        ...

    def confirm_lease(self) -> None:
        """LeaseLostError unless the scheduler still holds the lease (before a write through another
        connection)."""
        ...

    def add_runs(self, configs: Sequence[Mapping[str, object]]) -> list[int]:
        """Add runs (training configs, missing keys at their defaults) to the experiment: their ids, in
        order; a config already there gives its existing run. New runs are trained like the grid's."""
        ...

    def request_evaluations(
        self,
        snapshot_ids: Sequence[int],
        target_names: Sequence[str],
        *,
        episodes: int,
        steps_per_seed: int,
        deterministic: bool = True,
        purpose: str = "validation",
    ) -> int:
        """Evaluate snapshots on targets with this budget; how many (snapshot, target) were new."""
        ...

    def request_stop(self, run_id: int, status: str = "pruned", reason: str | None = None) -> bool:
        """Stop a run at the scheduler's next tick and mark it `status`; False if it had ended."""
        ...


class SchedulerHook(Protocol):
    def on_start(self, ctl: SchedulerControl) -> None:
        """After the scheduler has loaded the experiment, before it starts any job."""
        ...

    def on_evaluation(self, ctl: SchedulerControl, record: EvaluationRecord) -> None:
        """After an evaluation row (and its episodes) is committed."""
        ...

    def on_iterations(self, ctl: SchedulerControl, records: Sequence[IterationRecord]) -> None:
        """After a training result's iterations (their metrics and snapshots) are committed. Optional:
        a hook without it is not called."""
        ...

    def on_run_ended(self, ctl: SchedulerControl, run_id: int, status: str) -> None:
        """After a run is marked finished, failed, pruned or cancelled."""
        ...

    def on_tick(self, ctl: SchedulerControl) -> None:
        """Once per pass of the event loop (at least every second or so), after the pass has started
        what the free slots allow: work that can wait for it (reading the database, say) is best
        noted in the other calls and done here, once per pass, where it delays no job's start."""
        ...

    def finished(self) -> bool:
        """Whether the hook has no more work: the scheduler ends once every hook has and no job runs."""
        ...

    def on_stop(self, ctl: SchedulerControl) -> None:
        """After the scheduler's last pass, however it ends (finished, cancelled, interrupted, or on an
        error): release what the hook holds. Optional: a hook without it is not called."""
        ...


class BaseHook:
    """A hook that does nothing: subclass it and override what you need."""

    def on_start(self, ctl: SchedulerControl) -> None:
        pass

    def on_evaluation(self, ctl: SchedulerControl, record: EvaluationRecord) -> None:
        pass

    def on_iterations(self, ctl: SchedulerControl, records: Sequence[IterationRecord]) -> None:
        pass

    def on_run_ended(self, ctl: SchedulerControl, run_id: int, status: str) -> None:
        pass

    def on_tick(self, ctl: SchedulerControl) -> None:
        pass

    def finished(self) -> bool:
        return True

    def on_stop(self, ctl: SchedulerControl) -> None:
        pass


class HookCalls:
    """One scheduler's hooks, each call made on every hook in order with the scheduler's control.
    `on_iterations` and `on_stop` came after the first hooks: a hook without them is not called."""

    def __init__(self, hooks: Sequence[SchedulerHook], ctl: SchedulerControl) -> None:
        self.hooks = list(hooks)
        self.ctl = ctl
        self._iteration_hooks = [h for h in self.hooks if hasattr(h, "on_iterations")]
        self._stop_hooks = [h for h in self.hooks if hasattr(h, "on_stop")]

    @property
    def want_iterations(self) -> bool:
        """Whether a hook is called with training results (else the loop need not build the records)."""
        return bool(self._iteration_hooks)

    def start(self) -> None:
        for hook in self.hooks:
            hook.on_start(self.ctl)

    def evaluation(self, record: EvaluationRecord) -> None:
        for hook in self.hooks:
            hook.on_evaluation(self.ctl, record)

    def iterations(self, records: Sequence[IterationRecord]) -> None:
        for hook in self._iteration_hooks:
            hook.on_iterations(self.ctl, records)

    def run_ended(self, run_id: int, status: str) -> None:
        for hook in self.hooks:
            hook.on_run_ended(self.ctl, run_id, status)

    def tick(self) -> None:
        for hook in self.hooks:
            hook.on_tick(self.ctl)

    def finished(self) -> bool:
        return all(hook.finished() for hook in self.hooks)

    def stop(self) -> None:
        for hook in self._stop_hooks:
            hook.on_stop(self.ctl)
