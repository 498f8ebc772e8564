"""The scheduler's event loop: keeps training and evaluation jobs in flight on a backend.

One scheduler serves one experiment. Results are written as jobs finish (by the recorder, the only
database writer; the evaluation jobs that are ready together in one transaction), so a crash loses at
most the work in flight; ``orch resume`` restarts unfinished runs
from their last snapshot. A training actor always has its next iteration queued behind the running one,
so it never waits on this process.
"""

from __future__ import annotations

import functools
import logging
import os
import socket
import time
from collections.abc import Callable, Sequence

from db.lease import LeaseLostError
from db.models import PROTOCOL, ExperimentStatus, RunStatus
from db.queries import RequestedEvaluation
from db.session import Database, reconnecting
from orchestrator.grid.spec import Budget
from orchestrator.scheduler.backend import (
    IDLE_TRAINER_S,
    Backend,
    BackendDeadError,
    Future,
    LivenessWatch,
    RayBackend,
)
from orchestrator.scheduler.bulk_rows import FinishedBatch, iteration_records
from orchestrator.scheduler.control import Control
from orchestrator.scheduler.display import Display, LogDisplay, iteration_line
from orchestrator.scheduler.experiment_state import ExperimentState
from orchestrator.scheduler.failures import is_non_finite, one_line_error
from orchestrator.scheduler.hooks import HookCalls, SchedulerHook
from orchestrator.scheduler.inflight import EvalJob, InFlight, TrainingJob
from orchestrator.scheduler.polling import PollState
from orchestrator.scheduler.recorder import Recorder, RunStart
from orchestrator.scheduler.registry import standard_hooks
from orchestrator.scheduler.slots import SlotLimits, slot_limits
from orchestrator.scheduler.tally import EvalTally
from orchestrator.settings import Settings

log = logging.getLogger("orch.scheduler")

MAX_ATTEMPTS = 3
"""a run whose training job failed this many times (NaN or inf: once) is marked failed"""
NODE_TIMEOUT_S = 5.0
"""how long the loop waits for the name of the node a training actor runs on"""
IDLE_WAIT_S = 0.5
"""with no job in flight but a hook with more work: how long a pass of the loop waits"""


class Scheduler:
    """One experiment's event loop. Its state is in parts: `jobs` (in flight and waiting), `state`
    (the experiment as loaded), `polls` (when to look at the database again), `evals` (the tally);
    `hooks` calls its hooks."""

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
        self.limits_for: Callable[[float], SlotLimits] = functools.partial(
            slot_limits,
            train_cpus=train_cpus,
            max_training_jobs=max_training_jobs,
            max_eval_jobs=max_eval_jobs,
        )
        """the slot limits on a backend of that many CPUs"""
        self.backend: Backend = backend or RayBackend(settings.ray_address, train_cpus=train_cpus)
        self.liveness = LivenessWatch(self.backend)
        self.recorder = reconnecting(Recorder(db, experiment, log_path=log_path))  # survives a DB restart
        self.jobs = InFlight()
        self.state = ExperimentState()
        self.polls = PollState()
        self.evals = EvalTally()
        self.control = Control(
            self.recorder, picked_up=self._poll, stop_due=self.polls.stop_due, label=self.state.label
        )
        self.hooks = HookCalls([*hooks, *standard_hooks(settings, experiment)], self.control)

    # --- set-up ---------------------------------------------------------------------------------
    def _load(self) -> None:
        loaded = self.recorder.load()
        self.state.take(loaded)
        if self.state.cancelled:
            return
        self.jobs.pending_runs.extend(loaded.pending_runs)
        protocol = self.state.protocol()
        for e in loaded.pending_evaluations:
            self.jobs.queue.add(e.snapshot_id, e.uri, e.target_env_id, e.target, protocol)
        self.polls.last_run_id = loaded.last_run_id
        self.polls.last_request_id = loaded.last_request_id
        self._queue_requests(loaded.pending_requests)
        self.evals.start_from(self.recorder.eval_counts(), len(self.jobs.queue))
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

    # --- main loop ------------------------------------------------------------------------------
    def run(self) -> str:
        """Work until every run and evaluation is done (or the experiment is cancelled)."""
        self._load()
        if self.state.cancelled:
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
            self.hooks.stop()

    def _run(self) -> str:
        if self.jobs.pending_runs and (unwritable := self._store_problem()) is not None:
            self.display.message(f"{unwritable}; fix it, then `orch resume {self.name}`")
            return self._finish(ExperimentStatus.FAILED)
        cpus = self.backend.start()
        limits = self.limits_for(cpus)
        self.display.message(
            f"scheduler pid {os.getpid()} on {socket.gethostname()}: runs to train "
            f"{len(self.jobs.pending_runs)}, evaluations queued {len(self.jobs.queue)}, CPUs {cpus:g}"
        )
        try:
            self.hooks.start()
            while True:
                self._heartbeat()
                if self._cancel_requested():
                    self._stop_all(RunStatus.CANCELLED)
                    return self._finish(ExperimentStatus.CANCELLED)
                if self.polls.stops_due:
                    self._apply_stops()
                self._fill(limits)  # what is queued starts before the hooks' work, which may be slow
                self.hooks.tick()
                self._fill(limits)  # and what the hooks added
                futures = self.jobs.futures()
                if not futures:  # a last look for work added from elsewhere before ending
                    self._poll()
                    self._apply_stops()
                    self._fill(limits)
                    futures = self.jobs.futures()
                if not futures:
                    if self.hooks.finished():
                        break
                    time.sleep(IDLE_WAIT_S)
                    continue
                finished_evals: list[EvalJob] = []
                for fut in self.backend.wait(futures, timeout=1.0):
                    job = self.jobs.pop(fut)
                    if isinstance(job, TrainingJob):
                        self._on_training_result(job)
                    else:
                        finished_evals.append(job)
                self._on_eval_results(finished_evals)
        except KeyboardInterrupt:  # runs in flight go back to pending: `orch resume` continues them
            self._stop_all(RunStatus.PENDING)
            self.recorder.mark_stopped()
            raise
        except BackendDeadError as exc:  # its jobs are gone with it: nothing to stop there
            self.recorder.stop_runs([job.run_id for job in self.jobs.training.values()], RunStatus.PENDING)
            self.jobs.clear()
            self.recorder.mark_stopped()
            self.display.message(f"stopping: {exc}; `orch resume {self.name}` continues once it is back")
            raise
        finally:
            self.backend.shutdown()
        return self._finish(self._final_status())

    def _fill(self, limits: SlotLimits) -> None:
        """Start what the free slots allow (`plan_slots`): training on the CPUs evaluation does not
        ask for, on idle actors first; then evaluation batches, on the idle actors left (lent) and on
        free CPUs, retiring idle actors whose CPUs they need."""
        jobs = self.jobs
        eval_batches = jobs.queue.batches(self.state.evaluate.batch)
        plan = jobs.plan(
            limits,
            pending_runs=len(jobs.pending_runs),
            eval_batches=eval_batches,
            idle_trainers=self.backend.idle_trainers(),
        )
        started = 0
        while started < plan.train and jobs.pending_runs:
            if self._start_run(jobs.pending_runs.popleft()):
                started += 1
        # again with what did start (a run may have had nothing left to do)
        plan = jobs.plan(
            limits, pending_runs=0, eval_batches=eval_batches, idle_trainers=self.backend.idle_trainers()
        )
        if plan.retire:
            self.backend.retire_idle(plan.retire)
        for _ in range(plan.lend):
            self._submit_eval(on_trainer=True)
        for _ in range(plan.evaluate):
            self._submit_eval()
        if not jobs.pending_runs:
            self.backend.retire_idle(idle_for_s=IDLE_TRAINER_S)

    # --- training -------------------------------------------------------------------------------
    def _start_run(self, run_id: int) -> bool:
        """Start (or restart from its last snapshot) one run's training actor; False if nothing to do."""
        from db.store import SnapshotStore

        start = self.recorder.start_run(run_id, verify=SnapshotStore(self.settings.store_url).verify)
        if not isinstance(start, RunStart):
            if start == RunStatus.FINISHED:
                self.display.run_ended(run_id, "finished")
            return False
        if start.skipped:
            self.jobs.queue.discard(start.dropped_snapshots)
            self.display.message(
                f"run {run_id}: resuming from iteration {start.resumed_at}; these later snapshots do not "
                f"verify and are trained again: {'; '.join(start.skipped)}"
            )
        from workers.config import TrainConfig
        from workers.jobs import InitFrom

        backend = self.backend
        config = TrainConfig.from_dict(start.config)
        init = None if start.init_uri is None else InitFrom(start.init_uri, start.fresh_optimizer)
        actor = backend.start_trainer(config, self.settings.store_url, start.resume_uri, init)
        future = backend.run_iteration(actor)
        # an actor runs its calls in order: ask for the node before queueing the second iteration
        node_ref = backend.node_of(actor)
        total = start.total_iterations
        ahead = backend.run_iteration(actor) if start.resumed_at + 2 <= total else None
        self.jobs.training[future] = TrainingJob(run_id, actor, future, total, node_ref=node_ref, ahead=ahead)
        self.display.run_started(
            run_id, self.state.label(run_id, start.fallback_label), start.resumed_at, total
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
            self.jobs.training[current] = TrainingJob(
                job.run_id, job.actor, current, job.total_iterations, ahead=ahead
            )
        node = self._node_quietly(job.node_ref)
        new_snaps = self.recorder.record_iterations(job.run_id, results, node)
        if self.hooks.want_iterations and results:
            self.hooks.iterations(iteration_records(job.run_id, results))
        for r in results:
            log.info("%s", iteration_line(job.run_id, job.total_iterations, r))
        protocol, targets = self.state.protocol(), self.state.targets
        for sid, uri in new_snaps:
            for tid, tname in targets:
                self.jobs.queue.add(sid, uri, tid, tname, protocol)
        self.evals.total += len(new_snaps) * len(targets)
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
        if is_non_finite(exc):  # a retry from the same snapshot diverges again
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
        self.hooks.run_ended(job.run_id, status.value)

    # --- evaluation -----------------------------------------------------------------------------
    def _submit_eval(self, *, on_trainer: bool = False) -> None:
        """Submit the next batch of the queue: as a job of its own, or on an idle actor."""
        batch = self.jobs.queue.take(self.state.evaluate.batch)
        if batch is None:
            return
        from workers.jobs import SnapshotToEvaluate

        budget = batch.budget
        future = self.backend.submit_evaluation(
            self.settings.store_url,
            [SnapshotToEvaluate(snapshot_id=item.snapshot_id, uri=item.uri) for item in batch.items],
            batch.target,
            budget.episodes,
            budget.steps_per_seed,
            budget.deterministic,
            on_idle_trainer=on_trainer,
        )
        self.jobs.evaluating[future] = EvalJob(future, batch)  # lent where an idle actor took it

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
                    self.evals.failed += len(batch.items)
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
        self.evals.done += recorded.written
        self.evals.unloadable += recorded.failed
        self._show_evaluations()
        for record in recorded.records:
            self.hooks.evaluation(record)

    def _queue_requests(self, requests: Sequence[RequestedEvaluation]) -> None:
        for r in requests:
            budget = Budget(r.episodes, r.steps_per_seed, r.deterministic, r.purpose)
            self.jobs.queue.add(r.snapshot_id, r.uri, r.target_env_id, r.target, budget, r.request_id)
        self.polls.saw_requests(requests)
        self.evals.total += len(requests)

    def _show_evaluations(self) -> None:
        self.display.evaluations(*self.evals.shown())

    # --- bookkeeping ----------------------------------------------------------------------------
    def _cancel_requested(self) -> bool:
        """Whether `orch cancel` was asked, read at most every `polling.CANCEL_CHECK_S`."""
        if not self.polls.cancel_check_due(time.monotonic()):
            return False
        return bool(self.recorder.cancel_requested())

    def _heartbeat(self) -> None:
        """Every heartbeat (the recorder's thread beats): look for work added from elsewhere."""
        if self.recorder.lost is not None:
            raise self.recorder.lost
        now = time.monotonic()
        if not self.polls.beat_due(now):
            return
        self.liveness.check(now)
        self._poll()
        self.polls.stops_due = True

    # --- work added while the scheduler runs (add_runs, request_evaluations, request_stop) --------
    def _poll(self) -> None:
        self._poll_runs()
        self._poll_requests()

    def _poll_runs(self) -> None:
        new = self.recorder.new_runs(self.polls.last_run_id)
        if not new:
            return
        self.polls.saw_runs(new)
        self.jobs.add_runs(new)
        self.state.labels = self.recorder.labels()
        self.evals.expected = self.recorder.eval_counts().expected

    def _poll_requests(self) -> None:
        self._queue_requests(self.recorder.new_requests(self.polls.last_request_id))
        self._show_evaluations()

    def _apply_stops(self) -> None:
        """Stop the runs asked to stop: kill their actors (or drop them from the queue), mark them."""
        self.polls.stops_due = False
        for stop in self.recorder.stop_requests():
            for job in self.jobs.take_run(stop.run_id):
                self.backend.kill(job.actor)
            self.recorder.end_run(stop.run_id, stop.status, error=stop.reason)
            self.display.run_ended(stop.run_id, stop.status.value)
            self.hooks.run_ended(stop.run_id, stop.status.value)

    def _stop_all(self, status: RunStatus | None) -> None:
        for job in self.jobs.training.values():
            self.backend.kill(job.actor)
            if status is not None:
                self.recorder.stop_runs([job.run_id], status)
        for fut in self.jobs.evaluating:
            self.backend.cancel(fut)
        self.jobs.clear()

    def _final_status(self) -> ExperimentStatus:
        statuses = self.recorder.run_statuses()
        for line in self.evals.problems(self.name):
            self.display.message(line)
        if RunStatus.FAILED in statuses or self.evals.failing():
            return ExperimentStatus.FAILED
        if RunStatus.CANCELLED in statuses:
            return ExperimentStatus.CANCELLED
        return ExperimentStatus.FINISHED

    def _finish(self, status: ExperimentStatus) -> str:
        self.recorder.finish(status)
        self.display.message(f"experiment {self.name} {status.value}")
        return status.value
