"""The event loop's jobs: those in flight on the backend, and the work waiting for a free slot.

`InFlight` holds the training jobs (one per run training, keyed by the future of the iteration
awaited), the evaluation jobs submitted, the runs waiting to start and the evaluations waiting in
the queue. It starts and stops nothing itself: the loop does, through the backend.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

from orchestrator.scheduler.backend import Future, TrainerHandle
from orchestrator.scheduler.evalqueue import EvalBatch, Queue
from orchestrator.scheduler.slots import SlotLimits, SlotPlan, plan_slots

if TYPE_CHECKING:  # annotations only
    from workers.jobs import IterationResult, SnapshotEvaluation


@dataclass
class TrainingJob:
    run_id: int
    actor: TrainerHandle
    future: Future[list[IterationResult]]
    """the actor's call whose result is awaited: one iteration"""
    total_iterations: int
    node_ref: Future[str] | None = None
    ahead: Future[list[IterationResult]] | None = None
    """the next iteration's call, already queued on the actor behind `future` (None at the last)"""


@dataclass
class EvalJob:
    future: Future[list[SnapshotEvaluation]]
    batch: EvalBatch

    @property
    def on_trainer(self) -> bool:
        """lent to an idle actor of the pool (its CPUs are the actor's), not a job of its own"""
        return self.future.lent

    @property
    def target_env_id(self) -> int:
        return self.batch.target_env_id

    @property
    def snapshot_ids(self) -> list[int]:
        return [item.snapshot_id for item in self.batch.items]


@dataclass
class InFlight:
    """The jobs running and the work waiting: what `plan_slots` plans from."""

    training: dict[Future[list[IterationResult]], TrainingJob] = field(default_factory=dict)
    """the training jobs running, by the future of the iteration awaited"""
    evaluating: dict[Future[list[SnapshotEvaluation]], EvalJob] = field(default_factory=dict)
    """the evaluation jobs submitted, by their future"""
    pending_runs: deque[int] = field(default_factory=deque)
    """runs waiting to start, in the order they start"""
    queue: Queue = field(default_factory=Queue)
    """evaluations waiting to be submitted"""

    def futures(self) -> list[Future[object]]:
        """Every future awaited: the training jobs' first, then the evaluation jobs'."""
        return [*self.training, *self.evaluating]

    def pop(self, future: Future[object]) -> TrainingJob | EvalJob:
        """The job of a finished future, no longer in flight."""
        if future in self.training:  # a future of one of the two dicts: its own type there
            return self.training.pop(cast(Any, future))
        return self.evaluating.pop(cast(Any, future))

    def plan(
        self, limits: SlotLimits, *, pending_runs: int, eval_batches: int, idle_trainers: int
    ) -> SlotPlan:
        """What to start now (`plan_slots`), with the jobs in flight as they are."""
        return plan_slots(
            limits,
            training=len(self.training),
            evaluating=len(self.evaluating),
            pending_runs=pending_runs,
            eval_batches=eval_batches,
            idle_trainers=idle_trainers,
            lent=sum(job.on_trainer for job in self.evaluating.values()),
        )

    def add_runs(self, run_ids: Iterable[int]) -> None:
        """Queue the runs that are neither waiting nor training already."""
        known = set(self.pending_runs) | {job.run_id for job in self.training.values()}
        self.pending_runs.extend(run_id for run_id in run_ids if run_id not in known)

    def take_run(self, run_id: int) -> list[TrainingJob]:
        """Take the run out of the jobs training and the runs waiting: its training jobs, whose actors
        the caller stops."""
        jobs = [(fut, job) for fut, job in self.training.items() if job.run_id == run_id]
        for fut, _ in jobs:
            del self.training[fut]
        if run_id in self.pending_runs:
            self.pending_runs.remove(run_id)
        return [job for _, job in jobs]

    def clear(self) -> None:
        """Forget every job in flight (stopped, or gone with the backend); the waiting work stays."""
        self.training.clear()
        self.evaluating.clear()
