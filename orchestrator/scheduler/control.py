"""The `SchedulerControl` hooks get: each call is one of the scheduler's recorder's transactions."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager

from sqlalchemy.orm import Session

from orchestrator.grid.spec import Budget
from orchestrator.scheduler.recorder import Recorder


class Control:
    """What hooks may ask of the scheduler: the recorder writes it, then the event loop is told
    (`picked_up`: look for new runs and evaluation requests; `stop_due`: apply stop requests)."""

    def __init__(
        self,
        recorder: Recorder,
        *,
        picked_up: Callable[[], None],
        stop_due: Callable[[], None],
        label: Callable[[int], str] | None = None,
    ) -> None:
        self._recorder = recorder
        self._picked_up = picked_up
        self._stop_due = stop_due
        self._label = label or (lambda run_id: f"run {run_id}")

    @property
    def experiment(self) -> str:
        return self._recorder.name

    def run_label(self, run_id: int) -> str:
        return self._label(run_id)

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A transaction of the scheduler's, fenced by its lease (`db.writes.fenced`): where a hook
        writes rows of its own. LeaseLostError, and nothing written, once another scheduler has the
        experiment (the scheduler then stops)."""
        with self._recorder.write() as s:
            yield s

    def confirm_lease(self) -> None:
        """LeaseLostError unless the scheduler still holds the lease: a hook calls it just before a
        write that goes through a connection of its own (the tuner's Optuna storage)."""
        self._recorder.confirm_lease()

    def add_runs(self, configs: Sequence[Mapping[str, object]]) -> list[int]:
        ids = self._recorder.add_runs(configs)
        self._picked_up()
        return ids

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
        budget = Budget(int(episodes), int(steps_per_seed), bool(deterministic), purpose)
        new = self._recorder.request_evaluations(snapshot_ids, target_names, budget)
        self._picked_up()
        return len(new)

    def request_stop(self, run_id: int, status: str = "pruned", reason: str | None = None) -> bool:
        stopping = self._recorder.request_stop(run_id, status, reason)
        self._stop_due()
        return stopping
