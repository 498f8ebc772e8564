"""The results recorder: the only code of the scheduler that writes the database.

Every write is one transaction through `Recorder._write`: metrics and snapshots of an iteration, the
evaluation jobs that finished together with their episodes, a run's status, the heartbeat. Writes are
idempotent, so `db.session.reconnecting` may repeat one whose connection dropped, even after its
commit. What the event loop needs from the database comes back as frozen records.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from sqlalchemy import delete, func, insert, select
from sqlalchemy.orm import Session

from db import lease, writes
from db.errors import DatabaseError
from db.lease import HEARTBEAT_EVERY_S, LeaseHeldError, LeaseLostError
from db.models import (
    TRAIN_METRIC_COLUMNS,
    EvaluationRequest,
    Experiment,
    ExperimentStatus,
    Role,
    Run,
    RunStatus,
    SchedulerProcess,
    Snapshot,
    TrainMetric,
    forget_starts,
    utcnow,
)
from db.queries import (
    RequestedEvaluation,
    experiment_summaries,
    experiment_targets,
    pending_evaluations,
    pending_requests,
)
from db.session import Database
from orchestrator.grid.additions import (
    Budget,
    insert_evaluation_requests,
    insert_runs,
    mark_stop,
    resolve_run,
)
from orchestrator.grid.labels import configuration_labels
from orchestrator.grid.spec import EvaluateSpec
from orchestrator.scheduler.bulk_rows import (
    EvaluationKey,
    FinishedBatch,
    finite,
    newest_verified_snapshot,
    write_evaluations,
)
from orchestrator.scheduler.outcomes import (
    EvalCounts,
    LoadedExperiment,
    RecordedEvaluations,
    RunStart,
    StopRequest,
)

if TYPE_CHECKING:  # annotations only
    from workers.jobs import IterationResult, SnapshotRecord

log = logging.getLogger("orch.scheduler")


class Recorder:
    """Writes for one scheduler, each while it holds the experiment's lease (db.lease).

    `load` takes the lease; every later write transaction first confirms (and renews) it, so once
    another scheduler has taken the experiment over, this one's writes are refused with LeaseLostError
    (kept in `lost`) and nothing of them lands.
    """

    def __init__(self, db: Database, experiment: str, *, log_path: str | None = None) -> None:
        self.db = db
        self.name = experiment
        self.log_path = log_path
        self.experiment_id = 0
        self.token: int | None = None
        """the lease's fencing token while this scheduler holds it"""
        self.lost: LeaseLostError | None = None
        self._sched_id = 0
        self._beat_stop = threading.Event()
        self._beat_thread: threading.Thread | None = None
        self._notes: dict[int, str] = {}
        """per run: the snapshots it was resumed past, kept as its error once it finishes"""
        self._reported: set[EvaluationKey] = set()
        """the evaluations this scheduler has reported to the event loop"""
        self._reported_snapshots: set[int] = set()
        """the protagonist snapshots this scheduler has reported to the event loop (to evaluate)"""

    @contextmanager
    def write(self) -> Iterator[Session]:
        """One write transaction, refused (LeaseLostError, nothing written) unless this scheduler
        still holds the lease (`db.writes.fenced`): every write of the scheduler and its hooks."""
        if self.lost is not None:
            raise self.lost
        if self.token is None:
            raise LeaseLostError(f"the scheduler of {self.name} holds no lease (not loaded, or stopped)")
        try:
            with writes.fenced(self.db, self.experiment_id, self.token) as s:
                yield s
        except LeaseLostError as exc:
            self.lost = exc
            raise

    def confirm_lease(self) -> None:
        """Confirm and renew the lease in a transaction of its own (before a write that goes through
        another connection: Optuna's storage); LeaseLostError once it is lost."""
        with self.write():
            pass

    # --- the experiment -------------------------------------------------------------------------
    def load(self) -> LoadedExperiment:
        """Take the experiment's lease, mark it running and its unfinished runs pending, and register
        this scheduler. Raises LeaseHeldError if another live scheduler has it."""
        for attempt in range(3):
            try:
                return self._load()
            except LeaseHeldError:
                raise
            except DatabaseError:  # another scheduler took the lease in the same instant: look again
                if attempt == 2:
                    raise
                time.sleep(0.2 * (attempt + 1))
        raise AssertionError("unreachable")

    def _load(self) -> LoadedExperiment:
        with writes.unfenced(self.db, writes.Unfenced.TAKING_THE_LEASE) as s:
            exp = s.scalar(select(Experiment).where(Experiment.name == self.name))
            if exp is None:
                raise RuntimeError(f"no experiment named {self.name!r}")
            self.experiment_id = exp.id
            evaluate = EvaluateSpec.from_json(exp.evaluate_json)
            if exp.status == ExperimentStatus.CANCELLED:
                return LoadedExperiment(exp.id, evaluate, True, (), {}, (), ())
            token = lease.acquire(s, exp.id, self.name)
            exp.status = ExperimentStatus.RUNNING
            # runs left "running" by a scheduler that died are ours to restart
            pending = []
            for run in s.scalars(
                select(Run)
                .where(Run.experiment_id == exp.id, Run.status.in_((RunStatus.PENDING, RunStatus.RUNNING)))
                .order_by(Run.id)
            ):
                run.status = RunStatus.PENDING
                pending.append(run.id)
            proc = SchedulerProcess(
                experiment_id=exp.id,
                host=socket.gethostname(),
                pid=os.getpid(),
                process_start=lease.process_start(os.getpid()),
                log_path=self.log_path,
            )
            s.add(proc)
            s.flush()
            self._sched_id = proc.id
            labels = self._labels(s)
            targets = tuple(experiment_targets(s, exp.id))
            evaluations = tuple(pending_evaluations(s, exp.id))
            requests = tuple(pending_requests(s, exp.id))
            last_request = s.scalar(
                select(func.max(EvaluationRequest.id)).where(EvaluationRequest.experiment_id == exp.id)
            )
        self.token = token
        return LoadedExperiment(
            exp.id,
            evaluate,
            False,
            tuple(pending),
            labels,
            targets,
            evaluations,
            requests,
            last_run_id=max(labels, default=0),
            last_request_id=int(last_request or 0),
        )

    def labels(self) -> dict[int, str]:
        with self.db.session() as s:
            return self._labels(s)

    def _labels(self, s: Session) -> dict[int, str]:
        runs = list(s.scalars(select(Run).where(Run.experiment_id == self.experiment_id).order_by(Run.id)))
        labels = configuration_labels([json.loads(r.config_json) for r in runs])
        return {r.id: f"{label} seed={r.seed}" for r, label in zip(runs, labels, strict=True)}

    def eval_counts(self) -> EvalCounts:
        with self.db.session() as s:
            summary = experiment_summaries(s, self.name)[0]
        return EvalCounts(summary.evaluations_done, summary.evaluations_expected)

    def cancel_requested(self) -> bool:
        with self.db.session() as s:
            status = s.scalar(select(Experiment.status).where(Experiment.id == self.experiment_id))
        return status == ExperimentStatus.CANCELLED

    def heartbeat(self) -> None:
        """Renew the lease and the heartbeat `orch status` shows."""
        with self.write() as s:
            proc = s.get(SchedulerProcess, self._sched_id)
            if proc is not None:
                proc.heartbeat_at = utcnow()

    def start_heartbeat(self) -> None:
        """Beat every HEARTBEAT_EVERY_S from a thread, however long the event loop's passes take."""

        def beat() -> None:
            while not self._beat_stop.wait(HEARTBEAT_EVERY_S):
                try:
                    self.heartbeat()
                except LeaseLostError:
                    return
                except DatabaseError as exc:  # a busy database: the next beat may get through
                    log.warning("heartbeat: %s", exc)

        self._beat_stop.clear()
        self._beat_thread = threading.Thread(target=beat, name="orch-heartbeat", daemon=True)
        self._beat_thread.start()

    def stop_heartbeat(self) -> None:
        self._beat_stop.set()
        if self._beat_thread is not None:
            self._beat_thread.join(timeout=10)
            self._beat_thread = None

    def run_statuses(self) -> set[RunStatus]:
        with self.db.session() as s:
            return set(s.scalars(select(Run.status).where(Run.experiment_id == self.experiment_id)))

    def finish(self, status: ExperimentStatus) -> None:
        with self.write() as s:
            exp = s.get(Experiment, self.experiment_id)
            assert exp is not None
            exp.status = status
        self.mark_stopped()

    def mark_stopped(self) -> None:
        """Record that this scheduler stopped, and give the lease back (nothing once given back)."""
        self.stop_heartbeat()
        if self.token is None or self.lost is not None:
            return
        with self.write() as s:
            proc = s.get(SchedulerProcess, self._sched_id)
            if proc is not None:
                proc.stopped_at = utcnow()
                proc.heartbeat_at = utcnow()
            if self.token is not None:
                lease.release(s, self.experiment_id, self.token)
        self.token = None

    # --- runs -----------------------------------------------------------------------------------
    def start_run(
        self, run_id: int, verify: Callable[[str], str | None] | None = None
    ) -> RunStart | RunStatus:
        """Mark the run running from its last protagonist snapshot; its status instead if nothing is to
        be trained (cancelled, or finished: it is marked so).

        With `verify` (a store's: None when the object at a URI is sound, else why not), the last
        snapshot that verifies: newer ones are dropped (said in the run's error) and trained again.
        """
        with self.write() as s:
            run = s.get(Run, run_id)
            assert run is not None
            if run.status == RunStatus.CANCELLED:
                return RunStatus.CANCELLED
            last, skipped = newest_verified_snapshot(s, run_id, verify or (lambda uri: None))
            resumed_at = last.iteration if last is not None else 0
            dropped: frozenset[int] = frozenset()
            if skipped:
                note = (
                    f"resumed from iteration {resumed_at}: {len(skipped)} later snapshots do not verify "
                    f"(the newest: {skipped[0]})"
                )
                self._notes[run_id] = run.error = note[:2000]
                dropped = frozenset(
                    s.scalars(
                        select(Snapshot.id).where(Snapshot.run_id == run_id, Snapshot.iteration > resumed_at)
                    )
                )
                s.execute(forget_starts(list(dropped)))
                s.execute(delete(Snapshot).where(Snapshot.id.in_(dropped)))
            # iterations after the snapshot are trained again; their old metrics go
            s.execute(
                delete(TrainMetric).where(TrainMetric.run_id == run_id, TrainMetric.iteration > resumed_at)
            )
            run.iterations_done = resumed_at
            run.timesteps_done = last.timesteps if last is not None else 0
            run.status = RunStatus.RUNNING
            run.attempts += 1
            run.started_at = run.started_at or utcnow()
            if resumed_at >= run.total_iterations:
                run.status = RunStatus.FINISHED
                run.finished_at = utcnow()
                return RunStatus.FINISHED
            config = json.loads(run.config_json)
            return RunStart(
                run_id=run_id,
                config=config,
                resume_uri=last.uri if last is not None else None,
                resumed_at=resumed_at,
                total_iterations=run.total_iterations,
                fallback_label=f"{run.algorithm} seed={run.seed}",
                skipped=tuple(skipped),
                dropped_snapshots=dropped,
                init_uri=run.init_uri if last is None else None,
                fresh_optimizer=bool((config.get("init_from") or {}).get("fresh_optimizer", True)),
            )

    def record_iterations(
        self, run_id: int, results: Sequence[IterationResult], node: str | None
    ) -> list[tuple[int, str]]:
        """Write the iterations' metrics and snapshots; the new protagonist snapshots (id, uri).

        Safe to repeat: an iteration's metrics replace the ones written before, and a snapshot already
        recorded (by a commit whose acknowledgement was lost) is not written again but is still
        returned, once per scheduler, so that it is evaluated."""
        with self.write() as s:
            run = s.get(Run, run_id)
            assert run is not None
            if node is not None:
                run.node = node
            metrics = []
            for r in results:
                phase = Role(r.phase)
                s.execute(
                    delete(TrainMetric).where(
                        TrainMetric.run_id == run_id,
                        TrainMetric.iteration == r.iteration,
                        TrainMetric.phase == phase,
                    )
                )
                known = {k: finite(r.metrics.get(k)) for k in TRAIN_METRIC_COLUMNS}
                extra = {k: v for k, v in r.metrics.items() if k not in TRAIN_METRIC_COLUMNS and k != "phase"}
                metrics.append(
                    {
                        "run_id": run_id,
                        "iteration": r.iteration,
                        "phase": phase,
                        "timesteps": r.timesteps,
                        "extra_json": json.dumps({k: finite(v) for k, v in extra.items()}) if extra else None,
                        **known,
                    }
                )
                run.iterations_done = max(run.iterations_done, r.iteration)
                run.timesteps_done = max(run.timesteps_done, r.timesteps)
            if metrics:
                s.execute(insert(TrainMetric), metrics)
            new_snaps = self._write_snapshots(s, run_id, [snap for r in results for snap in r.snapshots])
        self._reported_snapshots.update(sid for sid, _ in new_snaps)
        return new_snaps

    def _write_snapshots(
        self, s: Session, run_id: int, snaps: Sequence[SnapshotRecord]
    ) -> list[tuple[int, str]]:
        """Insert the snapshots not recorded yet; the protagonist ones this scheduler has not reported."""
        if not snaps:
            return []
        existing = {
            (role, int(iteration)): (int(sid), uri)
            for sid, role, iteration, uri in s.execute(
                select(Snapshot.id, Snapshot.role, Snapshot.iteration, Snapshot.uri).where(
                    Snapshot.run_id == run_id, Snapshot.iteration.in_(sorted({x.iteration for x in snaps}))
                )
            )
        }
        rows: list[dict[str, Any]] = []
        for snap in snaps:
            key = (Role(snap.role), snap.iteration)
            if key in existing:
                continue
            existing[key] = (0, snap.uri)
            rows.append(
                {
                    "run_id": run_id,
                    "role": Role(snap.role),
                    "iteration": snap.iteration,
                    "timesteps": snap.timesteps,
                    "train_return": finite(snap.train_return),
                    "uri": snap.uri,
                    "sha256": snap.sha256,
                    "bytes": snap.bytes,
                }
            )
        if rows:
            ids = s.scalars(insert(Snapshot).returning(Snapshot.id, sort_by_parameter_order=True), rows).all()
            for sid, row in zip(ids, rows, strict=True):
                existing[(Role(row["role"]), int(row["iteration"]))] = (int(sid), str(row["uri"]))
        protagonist = sorted({snap.iteration for snap in snaps if Role(snap.role) == Role.PROTAGONIST})
        found = [existing[(Role.PROTAGONIST, i)] for i in protagonist]
        return [(sid, uri) for sid, uri in found if sid not in self._reported_snapshots]

    def record_failure(self, run_id: int, message: str) -> int:
        """Keep the run's error; the attempts it has had."""
        with self.write() as s:
            run = s.get(Run, run_id)
            assert run is not None
            run.error = message[:2000]
            return run.attempts

    def end_run(self, run_id: int, status: RunStatus, *, error: str | None = None) -> None:
        with self.write() as s:
            run = s.get(Run, run_id)
            assert run is not None
            if status == RunStatus.FINISHED:
                run.error = self._notes.get(run_id)
            elif error is not None:
                run.error = error[:2000]
            run.status = status
            run.finished_at = utcnow()

    # --- what others ask of the scheduler -------------------------------------------------------
    def new_runs(self, after_id: int) -> list[int]:
        """Pending runs added to the experiment since run `after_id` (by `add_runs`, from anywhere)."""
        with self.db.session() as s:
            return list(
                s.scalars(
                    select(Run.id)
                    .where(
                        Run.experiment_id == self.experiment_id,
                        Run.status == RunStatus.PENDING,
                        Run.id > after_id,
                    )
                    .order_by(Run.id)
                )
            )

    def new_requests(self, after_id: int) -> list[RequestedEvaluation]:
        with self.db.session() as s:
            return pending_requests(s, self.experiment_id, after_id)

    def stop_requests(self) -> list[StopRequest]:
        """Runs asked to stop (`request_stop`) that have not ended yet."""
        with self.db.session() as s:
            rows = s.execute(
                select(Run.id, Run.stop_status, Run.stop_reason).where(
                    Run.experiment_id == self.experiment_id,
                    Run.status.in_((RunStatus.PENDING, RunStatus.RUNNING)),
                    Run.stop_status.is_not(None),
                )
            ).all()
        return [StopRequest(int(i), RunStatus(st), reason) for i, st, reason in rows]

    def add_runs(self, configs: Sequence[Mapping[str, object]]) -> list[int]:
        with self.write() as s:
            exp = s.get(Experiment, self.experiment_id)
            assert exp is not None
            return insert_runs(s, exp, [resolve_run(c, exp.source) for c in configs])

    def request_evaluations(
        self, snapshot_ids: Sequence[int], target_names: Sequence[str], budget: Budget
    ) -> list[RequestedEvaluation]:
        with self.write() as s:
            exp = s.get(Experiment, self.experiment_id)
            assert exp is not None
            ids = insert_evaluation_requests(s, exp, snapshot_ids, target_names, budget)
        wanted = set(ids)
        return [r for r in self.new_requests(min(ids) - 1) if r.request_id in wanted] if ids else []

    def request_stop(self, run_id: int, status: str, reason: str | None) -> bool:
        with self.write() as s:
            run = s.get(Run, run_id)
            if run is None or run.experiment_id != self.experiment_id:
                from orchestrator.errors import BadInputError

                raise BadInputError(f"run {run_id} is not a run of experiment {self.name!r}")
            return mark_stop(s, run_id, status, reason)

    def stop_runs(self, run_ids: Sequence[int], status: RunStatus) -> None:
        """Mark unfinished runs among `run_ids` with `status` (their jobs were stopped)."""
        for run_id in run_ids:
            with self.write() as s:
                run = s.get(Run, run_id)
                if run is not None and run.status != RunStatus.FINISHED:
                    run.status = status

    # --- evaluations ----------------------------------------------------------------------------
    def record_evaluations(self, batches: Sequence[FinishedBatch]) -> RecordedEvaluations:
        """Write the finished batches' new evaluations and their episodes, all in one transaction. A NaN
        or infinite return is stored as NULL with the evaluation's status `non_finite`; a snapshot that
        could not be loaded gets a `failed` evaluation with its error. Results for snapshots that are
        gone meanwhile are dropped. Safe to repeat (`rows.write_evaluations`): rows are written once,
        and reported once per scheduler."""
        with self.write() as s:
            recorded, keys = write_evaluations(s, self.name, batches, self._reported)
        self._reported |= keys  # only once committed: a call rolled back reports them when repeated
        return recorded
