"""The scheduler's event loop: keeps training and evaluation jobs in flight on a backend.

One scheduler serves one experiment. Results are written as each job finishes (by the recorder, the only
database writer), so a crash loses at most the work in flight; ``orch resume`` restarts unfinished runs
from their last snapshot. A training actor always has its next iteration queued behind the running one,
so it never waits on this process.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

from db.models import ExperimentStatus, RunStatus
from db.session import Database
from orchestrator.scheduler.backend import Backend, Future, RayBackend, TrainerHandle
from orchestrator.scheduler.recorder import Recorder, RunStart
from orchestrator.scheduler.slots import SlotLimits, plan_slots, slot_limits
from orchestrator.settings import Settings
from orchestrator.spec import EvaluateSpec

if TYPE_CHECKING:  # annotations only: the workers' modules import torch
    from workers.evaluate import SnapshotEvaluation
    from workers.train import IterationResult

log = logging.getLogger("orch.scheduler")

HEARTBEAT_EVERY_S = 2.0
MAX_ATTEMPTS = 3
NODE_TIMEOUT_S = 5.0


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
    target_env_id: int
    snapshot_ids: list[int]


@dataclass
class Queue:
    """(snapshot_id, uri) waiting for evaluation, per target env."""

    by_target: dict[int, deque[tuple[int, str]]] = field(default_factory=lambda: defaultdict(deque))
    names: dict[int, str] = field(default_factory=dict)

    def add(self, snapshot_id: int, uri: str, target_id: int, target_name: str) -> None:
        self.by_target[target_id].append((snapshot_id, uri))
        self.names[target_id] = target_name

    def __len__(self) -> int:
        return sum(len(q) for q in self.by_target.values())

    def batches(self, batch: int) -> int:
        """How many `take(batch)` empty the queue."""
        return sum(-(-len(q) // batch) for q in self.by_target.values())

    def discard(self, snapshot_ids: frozenset[int]) -> None:
        """Forget the snapshots `snapshot_ids` (their rows are gone)."""
        for target_id, q in self.by_target.items():
            self.by_target[target_id] = deque(item for item in q if item[0] not in snapshot_ids)

    def take(self, batch: int) -> tuple[int, list[tuple[int, str]]] | None:
        """The longest queue's first ``batch`` snapshots: fuller batches amortise env and model set-up."""
        if not len(self):
            return None
        target_id = max(self.by_target, key=lambda t: len(self.by_target[t]))
        q = self.by_target[target_id]
        items = [q.popleft() for _ in range(min(batch, len(q)))]
        return target_id, items


class Scheduler:
    def __init__(
        self,
        db: Database,
        settings: Settings,
        experiment: str,
        *,
        display: Display | None = None,
        max_training_jobs: int | None = None,
        max_eval_jobs: int | None = None,
        train_cpus: int = 1,
        log_path: str | None = None,
        backend: Backend | None = None,
    ) -> None:
        self.db = db
        self.settings = settings
        self.name = experiment
        self.display: Display = display or LogDisplay()
        self.max_training_jobs = max_training_jobs
        self.max_eval_jobs = max_eval_jobs
        self.train_cpus = train_cpus
        self.backend: Backend = backend or RayBackend(settings.ray_address, train_cpus=train_cpus)
        self.recorder = Recorder(db, experiment, log_path=log_path)
        self.training: dict[Future[list[IterationResult]], TrainingJob] = {}
        self.evaluating: dict[Future[list[SnapshotEvaluation]], EvalJob] = {}
        self.queue = Queue()
        self.pending_runs: deque[int] = deque()
        self.labels: dict[int, str] = {}
        self.targets: list[tuple[int, str]] = []
        self.evaluate = EvaluateSpec()
        self.cancelled = False
        self._last_beat = 0.0
        self._evals_done = 0
        self._evals_total = 0
        self._evals_expected = 0
        self._evals_failed = 0
        self._evals_unloadable = 0
        """evaluations recorded as failed: their snapshot could not be loaded"""

    # --- set-up ---------------------------------------------------------------------------------
    def _load(self) -> None:
        loaded = self.recorder.load()
        self.evaluate = loaded.evaluate
        self.cancelled = loaded.cancelled
        if self.cancelled:
            return
        self.pending_runs.extend(loaded.pending_runs)
        self.labels = dict(loaded.labels)
        self.targets = list(loaded.targets)
        for sid, uri, tid, tname in loaded.pending_evaluations:
            self.queue.add(sid, uri, tid, tname)
        counts = self.recorder.eval_counts()
        self._evals_done = counts.done
        self._evals_total = counts.done + len(self.queue)
        self._evals_expected = counts.expected
        self._show_evaluations()

    # --- main loop ------------------------------------------------------------------------------
    def run(self) -> str:
        """Work until every run and evaluation is done (or the experiment is cancelled)."""
        self._load()
        if self.cancelled:
            return ExperimentStatus.CANCELLED.value
        cpus = self.backend.start()
        limits = slot_limits(
            cpus,
            self.train_cpus,
            has_targets=bool(self.targets),
            max_training_jobs=self.max_training_jobs,
            max_eval_jobs=self.max_eval_jobs,
        )
        self.display.message(
            f"scheduler pid {os.getpid()} on {socket.gethostname()}: {len(self.pending_runs)} runs to train, "
            f"{len(self.queue)} evaluations queued, {cpus:g} CPUs"
        )
        try:
            while True:
                self._heartbeat()
                if self.recorder.cancel_requested():
                    self._stop_all(RunStatus.CANCELLED)
                    return self._finish(ExperimentStatus.CANCELLED)
                self._fill(limits)
                futures: list[Future[object]] = [*self.training, *self.evaluating]
                if not futures:
                    break
                for fut in self.backend.wait(futures, timeout=1.0):
                    if fut in self.training:
                        self._on_training_result(self.training.pop(fut))  # type: ignore[call-overload]
                    else:
                        self._on_eval_result(self.evaluating.pop(fut))  # type: ignore[call-overload]
        except KeyboardInterrupt:
            self._stop_all(None)
            self.recorder.mark_stopped()
            raise
        finally:
            self.backend.shutdown()
        return self._finish(self._final_status())

    def _fill(self, limits: SlotLimits) -> None:
        """Start what the free slots allow: training first, then evaluation batches."""
        plan = plan_slots(
            limits,
            training=len(self.training),
            evaluating=len(self.evaluating),
            pending_runs=len(self.pending_runs),
            eval_batches=0,
        )
        started = 0
        while started < plan.train and self.pending_runs:
            if self._start_run(self.pending_runs.popleft()):
                started += 1
        plan = plan_slots(
            limits,
            training=len(self.training),
            evaluating=len(self.evaluating),
            pending_runs=0,
            eval_batches=self.queue.batches(self.evaluate.batch),
        )
        for _ in range(plan.evaluate):
            self._submit_eval()

    # --- training -------------------------------------------------------------------------------
    def _start_run(self, run_id: int) -> bool:
        """Start (or restart from its last snapshot) one run's training actor; False if nothing to do."""
        from db.store import SnapshotStore  # imports torch: only once there is a run to start

        start = self.recorder.start_run(run_id, verify=SnapshotStore(self.settings.store_url).verify)
        if not isinstance(start, RunStart):
            if start == RunStatus.FINISHED:
                self.display.run_ended(run_id, "finished")
            return False
        if start.skipped:
            self.queue.discard(start.dropped_snapshots)
            self.display.message(
                f"run {run_id}: resuming from iteration {start.resumed_at}; these later snapshots do not "
                f"verify and are trained again: {'; '.join(start.skipped)}"
            )
        from workers.train import TrainConfig

        backend = self.backend
        actor = backend.start_trainer(
            TrainConfig.from_dict(start.config), self.settings.store_url, start.resume_uri
        )
        future = backend.run_iteration(actor)
        # an actor runs its calls in order: ask for the node before queueing the second iteration
        node_ref = backend.node_of(actor)
        total = start.total_iterations
        ahead = backend.run_iteration(actor) if start.resumed_at + 2 <= total else None
        self.training[future] = TrainingJob(run_id, actor, future, total, node_ref=node_ref, ahead=ahead)
        self.display.run_started(
            run_id, self.labels.get(run_id, start.fallback_label), start.resumed_at, total
        )
        return True

    def _on_training_result(self, job: TrainingJob) -> None:
        try:
            results = self.backend.result(job.future)
        except Exception as exc:  # a crashed worker or a bug in the job: retry from the last snapshot
            self._on_training_failure(job, exc)
            return
        last_iter = results[-1].iteration if results else 0
        finished = last_iter >= job.total_iterations or not results
        if not finished:
            # The actor is already running the call queued behind this one; queue the call after it
            # before the writes below, so that the actor never waits on this process.
            current = job.ahead if job.ahead is not None else self.backend.run_iteration(job.actor)
            ahead = self.backend.run_iteration(job.actor) if last_iter + 2 <= job.total_iterations else None
            self.training[current] = TrainingJob(
                job.run_id, job.actor, current, job.total_iterations, ahead=ahead
            )
        node = self._node_quietly(job.node_ref)
        new_snaps = self.recorder.record_iterations(job.run_id, results, node)
        for sid, uri in new_snaps:
            for tid, tname in self.targets:
                self.queue.add(sid, uri, tid, tname)
        self._evals_total += len(new_snaps) * len(self.targets)
        self._show_evaluations()
        if finished:
            self._end_run(job, RunStatus.FINISHED)
        self.display.run_progress(job.run_id, last_iter)

    def _node_quietly(self, ref: Future[str] | None) -> str | None:
        if ref is None:
            return None
        try:
            return self.backend.result(ref, timeout=NODE_TIMEOUT_S)
        except Exception:
            return None

    def _on_training_failure(self, job: TrainingJob, exc: Exception) -> None:
        message = one_line_error(exc)
        attempts = self.recorder.record_failure(job.run_id, message)
        self.backend.kill(job.actor)
        if _is_non_finite(exc):  # a retry from the same snapshot diverges again
            self.display.message(f"run {job.run_id} failed, not retried: {message}")
            self._end_run(job, RunStatus.FAILED, kill=False)
        elif attempts < MAX_ATTEMPTS:
            self.display.message(f"run {job.run_id} failed ({message}); retrying from its last snapshot")
            if not self._start_run(job.run_id):
                self.display.run_ended(job.run_id, "not restarted")
        else:
            self.display.message(f"run {job.run_id} failed {attempts} times; giving up: {message}")
            self._end_run(job, RunStatus.FAILED, kill=False)

    def _end_run(self, job: TrainingJob, status: RunStatus, *, kill: bool = True) -> None:
        if kill:
            self.backend.kill(job.actor)
        self.recorder.end_run(job.run_id, status)
        self.display.run_ended(job.run_id, status.value)

    # --- evaluation -----------------------------------------------------------------------------
    def _submit_eval(self) -> None:
        taken = self.queue.take(self.evaluate.batch)
        if taken is None:
            return
        target_id, items = taken
        from workers.evaluate import SnapshotToEvaluate

        future = self.backend.submit_evaluation(
            self.settings.store_url,
            [SnapshotToEvaluate(snapshot_id=sid, uri=uri) for sid, uri in items],
            self.queue.names[target_id],
            self.evaluate.episodes,
            self.evaluate.steps_per_seed,
            self.evaluate.deterministic,
        )
        self.evaluating[future] = EvalJob(future, target_id, [sid for sid, _ in items])

    def _on_eval_result(self, job: EvalJob) -> None:
        try:
            results = self.backend.result(job.future)
        except Exception as exc:
            target = self.queue.names[job.target_env_id]
            self.display.message(
                f"evaluation of snapshots {job.snapshot_ids} on {target} failed: {one_line_error(exc)}"
            )
            self._evals_failed += len(job.snapshot_ids)
            return
        recorded = self.recorder.record_evaluations(job.target_env_id, results)
        target = self.queue.names[job.target_env_id]
        for fault in recorded.faults:
            self.display.message(f"evaluation on {target}: {fault}")
        self._evals_done += recorded.written
        self._evals_unloadable += recorded.failed
        self._show_evaluations()

    def _show_evaluations(self) -> None:
        self.display.evaluations(self._evals_done, max(self._evals_total, self._evals_expected))

    # --- bookkeeping ----------------------------------------------------------------------------
    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_beat < HEARTBEAT_EVERY_S:
            return
        self._last_beat = now
        self.recorder.heartbeat()

    def _stop_all(self, status: RunStatus | None) -> None:
        for job in self.training.values():
            self.backend.kill(job.actor)
            if status is not None:
                self.recorder.stop_runs([job.run_id], status)
        for fut in self.evaluating:
            self.backend.cancel(fut)
        self.training.clear()
        self.evaluating.clear()

    def _final_status(self) -> ExperimentStatus:
        statuses = self.recorder.run_statuses()
        if self._evals_failed:
            self.display.message(
                f"{self._evals_failed} evaluations failed (see above); `orch resume {self.name}` retries them"
            )
        if self._evals_unloadable:
            self.display.message(
                f"{self._evals_unloadable} evaluations failed: their snapshots could not be loaded"
            )
        if RunStatus.FAILED in statuses or self._evals_failed or self._evals_unloadable:
            return ExperimentStatus.FAILED
        if RunStatus.CANCELLED in statuses:
            return ExperimentStatus.CANCELLED
        return ExperimentStatus.FINISHED

    def _finish(self, status: ExperimentStatus) -> str:
        self.recorder.finish(status)
        self.display.message(f"experiment {self.name} {status.value}")
        return status.value


def _is_non_finite(exc: BaseException) -> bool:
    """Training diverged (NaN or inf); Ray's error for it is also an instance of the job's error type."""
    from workers.errors import NonFiniteError

    return isinstance(exc, NonFiniteError) or isinstance(getattr(exc, "cause", None), NonFiniteError)


def one_line_error(exc: BaseException) -> str:
    """The last line of an error (Ray wraps the worker's traceback above it)."""
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[-1] if text else ''}"
