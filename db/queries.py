"""Read models: frozen records built from the database, so callers never hold ORM rows."""

from __future__ import annotations

import functools
import json
import socket
from dataclasses import dataclass, field
from datetime import datetime
from typing import NamedTuple

from sqlalchemy import String, case, func, select, type_coerce
from sqlalchemy.orm import Session

from db.errors import NotFoundError
from db.lease import LEASE_TTL_S, process_alive
from db.models import (
    PROTOCOL,
    Evaluation,
    EvaluationRequest,
    EvaluationStatus,
    Experiment,
    ExperimentTarget,
    Role,
    Run,
    RunStatus,
    SchedulerProcess,
    Snapshot,
    TargetEnv,
    utcnow,
)

HEARTBEAT_STALE_S = LEASE_TTL_S
"""a scheduler on another host with no heartbeat for this long is dead (its lease has expired)"""


@dataclass(frozen=True)
class SchedulerInfo:
    pid: int
    host: str
    log_path: str | None
    started_at: datetime
    heartbeat_at: datetime
    stopped_at: datetime | None
    process_start: str | None = None

    @property
    def heartbeat_age_s(self) -> float:
        return (utcnow() - self.heartbeat_at).total_seconds()

    @property
    def alive(self) -> bool:
        """Not stopped, and on this host its process runs; on another, its heartbeat is recent."""
        if self.stopped_at is not None:
            return False
        if self.host == socket.gethostname():
            return process_alive(self.pid, self.process_start)
        return self.heartbeat_age_s < HEARTBEAT_STALE_S


@dataclass(frozen=True)
class RunInfo:
    id: int
    key: str
    algorithm: str
    clip: float
    seed: int
    status: str
    attempts: int
    error: str | None
    iterations_done: int
    total_iterations: int
    timesteps_done: int
    total_timesteps: int
    config_json: str
    init_snapshot_id: int | None = None
    """a fine-tuned run's starting snapshot (NULL: trained from scratch)"""
    init_origin: str | None = None
    """where that snapshot comes from, in words"""

    @functools.cached_property
    def config(self) -> dict[str, object]:
        """The run's resolved config (parsed when asked for: `orch status --json` never needs it)."""
        return json.loads(self.config_json)


@dataclass(frozen=True)
class ExperimentSummary:
    id: int
    name: str
    status: str
    created_at: datetime
    runs: int
    runs_by_status: dict[str, int]
    timesteps_done: int
    total_timesteps: int
    snapshots: int
    targets: int
    evaluations_done: int
    evaluations_expected: int
    scheduler: SchedulerInfo | None
    run_details: tuple[RunInfo, ...] = field(default=())
    evaluations_non_finite: int = 0
    """evaluations done whose returns are not all finite (their mean_return is NULL)"""
    evaluations_failed: int = 0
    """evaluations that could not be done (a corrupt or missing snapshot); counted in done"""
    provenance: dict[str, str | None] = field(default_factory=dict)
    """what submitted it (orch version and commit, Python/torch/mujoco/ray versions, host)"""

    @property
    def effective_status(self) -> str:
        """The status, except that a running experiment whose scheduler is gone is "interrupted"."""
        sched = self.scheduler
        if self.status in ("running", "pending") and sched is not None and not sched.alive:
            return "interrupted"
        return self.status

    def to_dict(self) -> dict[str, object]:
        sched = self.scheduler
        return {
            "name": self.name,
            "status": self.effective_status,
            "created_at": self.created_at.isoformat(),
            "runs": self.runs,
            "runs_by_status": self.runs_by_status,
            "timesteps_done": self.timesteps_done,
            "total_timesteps": self.total_timesteps,
            "snapshots": self.snapshots,
            "targets": self.targets,
            "evaluations_done": self.evaluations_done,
            "evaluations_expected": self.evaluations_expected,
            "evaluations_non_finite": self.evaluations_non_finite,
            "evaluations_failed": self.evaluations_failed,
            "scheduler": None
            if sched is None
            else {
                "alive": sched.alive,
                "pid": sched.pid,
                "host": sched.host,
                "log_path": sched.log_path,
                "heartbeat_age_s": round(sched.heartbeat_age_s, 1),
            },
            "run_details": [
                {
                    "id": r.id,
                    "key": r.key,
                    "algorithm": r.algorithm,
                    "clip": r.clip,
                    "seed": r.seed,
                    "status": r.status,
                    "attempts": r.attempts,
                    "error": r.error,
                    "iterations_done": r.iterations_done,
                    "total_iterations": r.total_iterations,
                    "timesteps_done": r.timesteps_done,
                    "total_timesteps": r.total_timesteps,
                    "init_snapshot_id": r.init_snapshot_id,
                    "init_origin": r.init_origin,
                }
                for r in self.run_details
            ],
            "provenance": self.provenance,
        }


def get_experiment(session: Session, name: str) -> Experiment:
    exp = session.scalar(select(Experiment).where(Experiment.name == name))
    if exp is None:
        raise NotFoundError(f"no experiment named {name!r}")
    return exp


def latest_scheduler(session: Session, experiment_id: int) -> SchedulerInfo | None:
    row = session.scalar(
        select(SchedulerProcess)
        .where(SchedulerProcess.experiment_id == experiment_id)
        .order_by(SchedulerProcess.id.desc())
        .limit(1)
    )
    if row is None:
        return None
    return SchedulerInfo(
        pid=row.pid,
        host=row.host,
        log_path=row.log_path,
        started_at=row.started_at,
        heartbeat_at=row.heartbeat_at,
        stopped_at=row.stopped_at,
        process_start=row.process_start,
    )


def run_infos(session: Session, experiment_id: int) -> tuple[RunInfo, ...]:
    """The experiment's runs, read as plain rows (no ORM objects, the status as its stored value, the
    config left as JSON until asked for): 10^5 runs in well under a second."""
    columns = (
        Run.id,
        Run.key,
        Run.algorithm,
        Run.clip,
        Run.seed,
        type_coerce(Run.status, String).label("status"),  # stored as the enum's value (values_callable)
        Run.attempts,
        Run.error,
        Run.iterations_done,
        Run.total_iterations,
        Run.timesteps_done,
        Run.total_timesteps,
        Run.config_json,
        Run.init_snapshot_id,
        Run.init_origin,
    )
    stmt = select(*columns).where(Run.experiment_id == experiment_id).order_by(Run.id)
    return tuple(RunInfo(**row._mapping) for row in session.connection().execute(stmt))


def experiment_summaries(
    session: Session, name: str | None = None, *, with_runs: bool = False
) -> list[ExperimentSummary]:
    """Progress of one experiment or all; aggregate queries only, so it stays fast on big databases."""
    stmt = select(Experiment).order_by(Experiment.id)
    if name is not None:
        stmt = stmt.where(Experiment.name == name)
    experiments = list(session.scalars(stmt))
    if name is not None and not experiments:
        raise NotFoundError(f"no experiment named {name!r}")
    out = []
    for exp in experiments:
        by_status = {
            s.value if isinstance(s, RunStatus) else str(s): n
            for s, n in session.execute(
                select(Run.status, func.count()).where(Run.experiment_id == exp.id).group_by(Run.status)
            )
        }
        # A pruned run is over: its iterations never trained are not to come, so it counts what it did.
        pruned = Run.status == RunStatus.PRUNED
        done, total, planned_snaps = session.execute(
            select(
                func.coalesce(func.sum(Run.timesteps_done), 0),
                func.coalesce(func.sum(case((pruned, Run.timesteps_done), else_=Run.total_timesteps)), 0),
                func.coalesce(func.sum(case((pruned, 0), else_=Run.planned_snapshots)), 0),
            ).where(Run.experiment_id == exp.id)
        ).one()
        snapshots, pruned_snaps = session.execute(
            select(func.count(), func.coalesce(func.sum(case((pruned, 1), else_=0)), 0))
            .select_from(Snapshot)
            .join(Run, Run.id == Snapshot.run_id)
            .where(Run.experiment_id == exp.id, Snapshot.role == Role.PROTAGONIST)
        ).one()
        targets = session.scalar(
            select(func.count()).select_from(ExperimentTarget).where(ExperimentTarget.experiment_id == exp.id)
        )
        by_eval_status = {
            (st.value if isinstance(st, EvaluationStatus) else str(st)): int(n)
            for st, n in session.execute(
                select(Evaluation.status, func.count())
                .select_from(Evaluation)
                .join(Snapshot, Snapshot.id == Evaluation.snapshot_id)
                .join(Run, Run.id == Snapshot.run_id)
                .join(
                    ExperimentTarget,
                    (ExperimentTarget.experiment_id == exp.id)
                    & (ExperimentTarget.target_env_id == Evaluation.target_env_id),
                )
                .where(Run.experiment_id == exp.id, Evaluation.purpose == PROTOCOL)
                .group_by(Evaluation.status)
            )
        }
        evaluations = sum(by_eval_status.values())
        out.append(
            ExperimentSummary(
                id=exp.id,
                name=exp.name,
                status=exp.status.value,
                created_at=exp.created_at,
                runs=sum(by_status.values()),
                runs_by_status=by_status,
                timesteps_done=int(done),
                total_timesteps=int(total),
                snapshots=int(snapshots or 0),
                targets=int(targets or 0),
                evaluations_done=evaluations,
                evaluations_expected=int(max(planned_snaps + pruned_snaps, snapshots or 0) * (targets or 0)),
                scheduler=latest_scheduler(session, exp.id),
                run_details=run_infos(session, exp.id) if with_runs else (),
                evaluations_non_finite=by_eval_status.get(EvaluationStatus.NON_FINITE.value, 0),
                evaluations_failed=by_eval_status.get(EvaluationStatus.FAILED.value, 0),
                provenance=json.loads(exp.provenance_json or "{}"),
            )
        )
    return out


def experiment_targets(session: Session, experiment_id: int) -> list[tuple[int, str]]:
    rows = session.execute(
        select(TargetEnv.id, TargetEnv.name)
        .join(ExperimentTarget, ExperimentTarget.target_env_id == TargetEnv.id)
        .where(ExperimentTarget.experiment_id == experiment_id)
        .order_by(TargetEnv.id)
    )
    return [(int(i), str(n)) for i, n in rows]


class PendingEvaluation(NamedTuple):
    """A protagonist snapshot not yet evaluated on one of its experiment's targets."""

    snapshot_id: int
    uri: str
    target_env_id: int
    target: str
    """the target's name"""


def pending_evaluations(session: Session, experiment_id: int) -> list[PendingEvaluation]:
    """The protocol's evaluations not recorded yet, in snapshot then target order."""
    targets = experiment_targets(session, experiment_id)
    snaps = session.execute(
        select(Snapshot.id, Snapshot.uri)
        .join(Run, Run.id == Snapshot.run_id)
        .where(Run.experiment_id == experiment_id, Snapshot.role == Role.PROTAGONIST)
        .order_by(Snapshot.id)
    ).all()
    done = set(
        session.execute(
            select(Evaluation.snapshot_id, Evaluation.target_env_id)
            .join(Snapshot, Snapshot.id == Evaluation.snapshot_id)
            .join(Run, Run.id == Snapshot.run_id)
            .where(Run.experiment_id == experiment_id, Evaluation.purpose == PROTOCOL)
        ).all()
    )
    return [
        PendingEvaluation(int(sid), str(uri), tid, tname)
        for sid, uri in snaps
        for tid, tname in targets
        if (sid, tid) not in done
    ]


@dataclass(frozen=True)
class RunProgress:
    """A run's latest training iteration, for the live view."""

    run_id: int
    iteration: int
    train_return: float | None
    steps_per_s: float | None


def latest_train_metrics(session: Session, run_ids: list[int]) -> dict[int, RunProgress]:
    """The protagonist's last recorded iteration of each run in `run_ids`."""
    from db.models import TrainMetric

    if not run_ids:
        return {}
    last = (
        select(TrainMetric.run_id, func.max(TrainMetric.iteration).label("iteration"))
        .where(TrainMetric.run_id.in_(run_ids), TrainMetric.phase == Role.PROTAGONIST)
        .group_by(TrainMetric.run_id)
        .subquery()
    )
    rows = session.execute(
        select(TrainMetric.run_id, TrainMetric.iteration, TrainMetric.train_return, TrainMetric.steps_per_s)
        .join(last, (last.c.run_id == TrainMetric.run_id) & (last.c.iteration == TrainMetric.iteration))
        .where(TrainMetric.phase == Role.PROTAGONIST)
    )
    return {int(r): RunProgress(int(r), int(i), ret, sps) for r, i, ret, sps in rows}


@dataclass(frozen=True)
class RequestedEvaluation:
    """An evaluation request (evaluation_requests) not answered yet."""

    request_id: int
    snapshot_id: int
    uri: str
    target_env_id: int
    target: str
    episodes: int
    steps_per_seed: int
    deterministic: bool
    purpose: str


def pending_requests(session: Session, experiment_id: int, after_id: int = 0) -> list[RequestedEvaluation]:
    """The experiment's evaluation requests with an id above `after_id` that no evaluation answers yet."""
    rows = session.execute(
        select(
            EvaluationRequest.id,
            EvaluationRequest.snapshot_id,
            Snapshot.uri,
            EvaluationRequest.target_env_id,
            TargetEnv.name,
            EvaluationRequest.episodes,
            EvaluationRequest.steps_per_seed,
            EvaluationRequest.deterministic,
            EvaluationRequest.purpose,
        )
        .join(Snapshot, Snapshot.id == EvaluationRequest.snapshot_id)
        .join(TargetEnv, TargetEnv.id == EvaluationRequest.target_env_id)
        .outerjoin(Evaluation, Evaluation.request_id == EvaluationRequest.id)
        .where(
            EvaluationRequest.experiment_id == experiment_id,
            EvaluationRequest.id > after_id,
            Evaluation.id.is_(None),
        )
        .order_by(EvaluationRequest.id)
    )
    return [
        RequestedEvaluation(int(i), int(sid), str(uri), int(tid), str(t), int(e), int(n), bool(d), str(p))
        for i, sid, uri, tid, t, e, n, d, p in rows
    ]
