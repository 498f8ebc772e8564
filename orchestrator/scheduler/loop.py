"""The scheduler's event loop: keeps training and evaluation jobs in flight on a backend.

One scheduler serves one experiment. Results are written as jobs finish (by the recorder, the only
database writer; the evaluation jobs that are ready together in one transaction), so a crash loses at
most the work in flight; ``orch resume`` restarts unfinished runs
from their last snapshot. A training actor always has its next iteration queued behind the running one,
so it never waits on this process.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

from db.lease import HEARTBEAT_EVERY_S, LeaseLostError
from db.models import PROTOCOL, ExperimentStatus, RunStatus
from db.queries import RequestedEvaluation
from db.session import Database, reconnecting
from orchestrator.grid.additions import Budget
from orchestrator.grid.spec import EvaluateSpec
from orchestrator.scheduler.backend import (
    IDLE_TRAINER_S,
    Backend,
    BackendDeadError,
    Future,
    LivenessWatch,
    RayBackend,
    TrainerHandle,
)
from orchestrator.scheduler.bulk_rows import FinishedBatch, iteration_records
from orchestrator.scheduler.control import Control
from orchestrator.scheduler.display import Display, LogDisplay
from orchestrator.scheduler.evalqueue import EvalBatch, Queue
from orchestrator.scheduler.hooks import SchedulerHook
from orchestrator.scheduler.recorder import Recorder, RunStart
from orchestrator.scheduler.registry import standard_hooks
from orchestrator.scheduler.slots import SlotLimits, plan_slots, slot_limits
from orchestrator.settings import Settings

log = logging.getLogger("orch.scheduler")

if TYPE_CHECKING:  # annotations only: the workers' modules import torch
    from workers.evaluate import SnapshotEvaluation
    from workers.train import IterationResult

MAX_ATTEMPTS = 3
NODE_TIMEOUT_S = 5.0
IDLE_WAIT_S = 0.5
CANCEL_CHECK_S = 0.2
"""with no job in flight but a hook with more work: how long a pass of the loop waits"""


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
    def target_env_id(self) -> int:
        return self.batch.target_env_id

    @property
    def snapshot_ids(self) -> list[int]:
        return [item.snapshot_id for item in self.batch.items]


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
        hooks: Sequence[SchedulerHook] = (),
    ) -> None:
        self.db = db
        self.settings = settings
        self.name = experiment
        self.display: Display = display or LogDisplay()
        self.max_training_jobs = max_training_jobs
        self.max_eval_jobs = max_eval_jobs
        self.train_cpus = train_cpus
        self.backend: Backend = backend or RayBackend(settings.ray_address, train_cpus=train_cpus)
        self.recorder = reconnecting(Recorder(db, experiment, log_path=log_path))  # survives a DB restart
        self.hooks = [*hooks, *standard_hooks(settings, experiment)]
        # on_iterations and on_stop came after the first hooks: one without them is not called
        self._iteration_hooks = [h for h in self.hooks if hasattr(h, "on_iterations")]
        self._stop_hooks = [h for h in self.hooks if hasattr(h, "on_stop")]
        self.control = Control(
            self.recorder,
            picked_up=self._poll,
            stop_due=self._stop_due,
            label=lambda run_id: self.labels.get(run_id, f"run {run_id}"),
        )
        self.training: dict[Future[list[IterationResult]], TrainingJob] = {}
        self.evaluating: dict[Future[list[SnapshotEvaluation]], EvalJob] = {}
        self.queue = Queue()
        self.pending_runs: deque[int] = deque()
        self.labels: dict[int, str] = {}
        self.targets: list[tuple[int, str]] = []
        self.evaluate = EvaluateSpec()
        self.cancelled = False
        self._last_beat = 0.0
        self.liveness = LivenessWatch(self.backend)
        self._last_cancel_check = float("-inf")
        self._last_run_id = 0
        self._last_request_id = 0
        self._stops_due = False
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
        protocol = self._protocol()
        for sid, uri, tid, tname in loaded.pending_evaluations:
            self.queue.add(sid, uri, tid, tname, protocol)
        self._last_run_id = loaded.last_run_id
        self._last_request_id = loaded.last_request_id
        self._queue_requests(loaded.pending_requests)
        counts = self.recorder.eval_counts()
        self._evals_done = counts.done
        self._evals_total = counts.done + len(self.queue)
        self._evals_expected = counts.expected
        self._show_evaluations()

    def _store_problem(self) -> str | None:
        """Why the snapshot store cannot take this experiment's snapshots; None when it can."""
        from db.objectfs import StoreError
        from db.store import SnapshotStore

        try:
            SnapshotStore(self.settings.store_url).check_writable()
        except StoreError as exc:
            return str(exc)
        return None

    def _protocol(self) -> Budget:
        e = self.evaluate
        return Budget(e.episodes, e.steps_per_seed, e.deterministic, PROTOCOL)

    # --- main loop ------------------------------------------------------------------------------
    def run(self) -> str:
        """Work until every run and evaluation is done (or the experiment is cancelled)."""
        self._load()
        if self.cancelled:
            return ExperimentStatus.CANCELLED.value
        self.recorder.start_heartbeat()
        try:
            return self._run()
        except LeaseLostError as exc:  # another scheduler has the experiment now: leave it all to it
            self._stop_all(None)
            self.display.message(f"stopping: {exc}")
            raise
        finally:
            self.recorder.stop_heartbeat()
            for hook in self._stop_hooks:
                hook.on_stop(self.control)

    def _run(self) -> str:
        if self.pending_runs and (unwritable := self._store_problem()) is not None:
            self.display.message(f"{unwritable}; fix it, then `orch resume {self.name}`")
            return self._finish(ExperimentStatus.FAILED)
        cpus = self.backend.start()
        limits = slot_limits(
            cpus,
            self.train_cpus,
            max_training_jobs=self.max_training_jobs,
            max_eval_jobs=self.max_eval_jobs,
        )
        self.display.message(
            f"scheduler pid {os.getpid()} on {socket.gethostname()}: runs to train {len(self.pending_runs)}, "
            f"evaluations queued {len(self.queue)}, CPUs {cpus:g}"
        )
        try:
            for hook in self.hooks:
                hook.on_start(self.control)
            while True:
                self._heartbeat()
                if self._cancel_requested():
                    self._stop_all(RunStatus.CANCELLED)
                    return self._finish(ExperimentStatus.CANCELLED)
                if self._stops_due:
                    self._apply_stops()
                self._fill(limits)  # what is queued starts before the hooks' work, which may be slow
                for hook in self.hooks:
                    hook.on_tick(self.control)
                self._fill(limits)  # and what the hooks added
                futures: list[Future[object]] = [*self.training, *self.evaluating]
                if not futures:  # a last look for work added from elsewhere before ending
                    self._poll()
                    self._apply_stops()
                    self._fill(limits)
                    futures = [*self.training, *self.evaluating]
                if not futures:
                    if all(hook.finished() for hook in self.hooks):
                        break
                    time.sleep(IDLE_WAIT_S)
                    continue
                finished_evals: list[EvalJob] = []
                for fut in self.backend.wait(futures, timeout=1.0):
                    if fut in self.training:  # a future of one of the two dicts: its own type there
                        self._on_training_result(self.training.pop(cast(Any, fut)))
                    else:
                        finished_evals.append(self.evaluating.pop(cast(Any, fut)))
                self._on_eval_results(finished_evals)
        except KeyboardInterrupt:  # runs in flight go back to pending: `orch resume` continues them
            self._stop_all(RunStatus.PENDING)
            self.recorder.mark_stopped()
            raise
        except BackendDeadError as exc:  # its jobs are gone with it: nothing to stop there
            self.recorder.stop_runs([job.run_id for job in self.training.values()], RunStatus.PENDING)
            self.training.clear()
            self.evaluating.clear()
            self.recorder.mark_stopped()
            self.display.message(f"stopping: {exc}; `orch resume {self.name}` continues once it is back")
            raise
        finally:
            self.backend.shutdown()
        return self._finish(self._final_status())

    def _fill(self, limits: SlotLimits) -> None:
        """Start what the free slots allow (`plan_slots`): training on the CPUs evaluation does not
        ask for, on idle actors first; then evaluation batches, retiring idle actors whose CPUs they
        need."""
        eval_batches = self.queue.batches(self.evaluate.batch)
        plan = plan_slots(
            limits,
            training=len(self.training),
            evaluating=len(self.evaluating),
            pending_runs=len(self.pending_runs),
            eval_batches=eval_batches,
            idle_trainers=self.backend.idle_trainers(),
        )
        started = 0
        while started < plan.train and self.pending_runs:
            if self._start_run(self.pending_runs.popleft()):
                started += 1
        plan = plan_slots(  # again with what did start (a run may have had nothing left to do)
            limits,
            training=len(self.training),
            evaluating=len(self.evaluating),
            pending_runs=0,
            eval_batches=eval_batches,
            idle_trainers=self.backend.idle_trainers(),
        )
        if plan.retire:
            self.backend.retire_idle(plan.retire)
        for _ in range(plan.evaluate):
            self._submit_eval()
        if not self.pending_runs:
            self.backend.retire_idle(idle_for_s=IDLE_TRAINER_S)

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
        from workers.config import TrainConfig
        from workers.finetune import InitFrom

        backend = self.backend
        config = TrainConfig.from_dict(start.config)
        init = None if start.init_uri is None else InitFrom(start.init_uri, start.fresh_optimizer)
        actor = backend.start_trainer(config, self.settings.store_url, start.resume_uri, init)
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
        if self._iteration_hooks and results:
            records = iteration_records(job.run_id, results)
            for hook in self._iteration_hooks:
                hook.on_iterations(self.control, records)
        for r in results:
            log.info("%s", iteration_line(job.run_id, job.total_iterations, r))
        protocol = self._protocol()
        for sid, uri in new_snaps:
            for tid, tname in self.targets:
                self.queue.add(sid, uri, tid, tname, protocol)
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
        """Record the run's end; its actor goes back to the pool when the run finished with nothing
        queued on it, else it is killed (`kill=False`: the caller has)."""
        if kill and status == RunStatus.FINISHED and job.ahead is None:
            self.backend.release(job.actor)
        elif kill:
            self.backend.kill(job.actor)
        self.recorder.end_run(job.run_id, status)
        self.display.run_ended(job.run_id, status.value)
        self._run_ended(job.run_id, status)

    def _run_ended(self, run_id: int, status: RunStatus) -> None:
        for hook in self.hooks:
            hook.on_run_ended(self.control, run_id, status.value)

    # --- evaluation -----------------------------------------------------------------------------
    def _submit_eval(self) -> None:
        batch = self.queue.take(self.evaluate.batch)
        if batch is None:
            return
        from workers.evaluate import SnapshotToEvaluate

        budget = batch.budget
        future = self.backend.submit_evaluation(
            self.settings.store_url,
            [SnapshotToEvaluate(snapshot_id=item.snapshot_id, uri=item.uri) for item in batch.items],
            batch.target,
            budget.episodes,
            budget.steps_per_seed,
            budget.deterministic,
        )
        self.evaluating[future] = EvalJob(future, batch)

    def _on_eval_results(self, jobs: Sequence[EvalJob]) -> None:
        """Record the finished evaluation jobs' results together: one transaction for all of them."""
        finished: list[FinishedBatch] = []
        for job in jobs:
            batch = job.batch
            try:
                results = self.backend.result(job.future)
            except Exception as exc:
                why = one_line_error(exc)
                self.display.message(
                    f"evaluation of snapshots {job.snapshot_ids} on {batch.target} failed: {why}"
                )
                if batch.budget.purpose == PROTOCOL:  # a request's asker reports its own failures
                    self._evals_failed += len(batch.items)
                continue
            request_ids = {item.snapshot_id: item.request_id for item in batch.items}
            finished.append(
                FinishedBatch(batch.target_env_id, batch.target, batch.budget, results, request_ids)
            )
        if not finished:
            return
        recorded = self.recorder.record_evaluations(finished)
        for fault in recorded.faults:
            self.display.message(f"evaluation {fault}")
        self._evals_done += recorded.written
        self._evals_unloadable += recorded.failed
        self._show_evaluations()
        for record in recorded.records:
            for hook in self.hooks:
                hook.on_evaluation(self.control, record)

    def _queue_requests(self, requests: Sequence[RequestedEvaluation]) -> None:
        for r in requests:
            budget = Budget(r.episodes, r.steps_per_seed, r.deterministic, r.purpose)
            self.queue.add(r.snapshot_id, r.uri, r.target_env_id, r.target, budget, r.request_id)
            self._last_request_id = max(self._last_request_id, r.request_id)
        self._evals_total += len(requests)

    def _show_evaluations(self) -> None:
        self.display.evaluations(self._evals_done, max(self._evals_total, self._evals_expected))

    # --- bookkeeping ----------------------------------------------------------------------------
    def _cancel_requested(self) -> bool:
        """Whether `orch cancel` was asked, read at most every CANCEL_CHECK_S: a pass of the loop may
        handle a single result, and a read per result costs round trips on a database server."""
        now = time.monotonic()
        if now - self._last_cancel_check < CANCEL_CHECK_S:
            return False
        self._last_cancel_check = now
        return bool(self.recorder.cancel_requested())

    def _heartbeat(self) -> None:
        """Every heartbeat (the recorder's thread beats): look for work added from elsewhere."""
        if self.recorder.lost is not None:
            raise self.recorder.lost
        now = time.monotonic()
        if now - self._last_beat < HEARTBEAT_EVERY_S:
            return
        self._last_beat = now
        self.liveness.check(now)
        self._poll()
        self._stops_due = True

    # --- work added while the scheduler runs (add_runs, request_evaluations, request_stop) --------
    def _poll(self) -> None:
        self._poll_runs()
        self._poll_requests()

    def _poll_runs(self) -> None:
        new = self.recorder.new_runs(self._last_run_id)
        if not new:
            return
        self._last_run_id = max(new)
        known = set(self.pending_runs) | {job.run_id for job in self.training.values()}
        self.pending_runs.extend(run_id for run_id in new if run_id not in known)
        self.labels = self.recorder.labels()
        self._evals_expected = self.recorder.eval_counts().expected

    def _poll_requests(self) -> None:
        self._queue_requests(self.recorder.new_requests(self._last_request_id))
        self._show_evaluations()

    def _stop_due(self) -> None:
        self._stops_due = True

    def _apply_stops(self) -> None:
        """Stop the runs asked to stop: kill their actors (or drop them from the queue), mark them."""
        self._stops_due = False
        for stop in self.recorder.stop_requests():
            for fut, job in list(self.training.items()):
                if job.run_id == stop.run_id:
                    del self.training[fut]
                    self.backend.kill(job.actor)
            if stop.run_id in self.pending_runs:
                self.pending_runs.remove(stop.run_id)
            self.recorder.end_run(stop.run_id, stop.status, error=stop.reason)
            self.display.run_ended(stop.run_id, stop.status.value)
            self._run_ended(stop.run_id, stop.status)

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
