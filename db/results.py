"""Read models for reports: one experiment's runs, evaluations and training metrics as frozen records."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import cast

from sqlalchemy import select
from sqlalchemy.orm import Session

from db.errors import NotFoundError
from db.models import (
    PROTOCOL,
    TRAIN_METRIC_COLUMNS,
    Evaluation,
    EvaluationStatus,
    ExperimentTarget,
    Role,
    Run,
    Snapshot,
    TargetEnv,
    TrainMetric,
)
from db.queries import experiment_summaries, get_experiment


@dataclass(frozen=True)
class ResultRun:
    id: int
    seed: int
    algorithm: str
    status: str
    config: dict[str, object]
    experiment: str = ""
    """the experiment's name"""


@dataclass(frozen=True)
class EvaluationRow:
    """One protagonist snapshot evaluated on one target (a row of `buffer_results`, plus its train return)."""

    run_id: int
    iteration: int
    timesteps: int
    target: str
    episodes: int
    mean_return: float
    std_return: float
    """population std over the episodes"""
    train_return: float | None
    """the snapshot's training return (mean return of the episodes its last rollout finished)"""
    uri: str = ""
    """where the snapshot is in the object store"""


@dataclass(frozen=True)
class TrainRow:
    """One `train_metrics` row: an iteration's update of one role."""

    run_id: int
    iteration: int
    phase: str
    timesteps: int
    values: dict[str, float | None]
    """the columns of TRAIN_METRIC_COLUMNS, and the `REPORTED_EXTRA_METRICS` its extra_json holds"""


REPORTED_EXTRA_METRICS = ("explained_variance",)
"""metrics of a train_metrics row's extra_json that the report plots"""


def _extra_metrics(extra_json: str | None) -> dict[str, float | None]:
    if not extra_json:
        return {}
    try:
        extra = json.loads(extra_json)
    except ValueError:
        return {}
    return {k: extra[k] for k in REPORTED_EXTRA_METRICS if isinstance(extra, dict) and k in extra}


@dataclass(frozen=True)
class ExperimentResults:
    name: str
    status: str
    source: str
    targets: tuple[str, ...]
    groups: dict[str, tuple[str, ...]]
    threshold: float | None
    runs: tuple[ResultRun, ...]
    evaluations: tuple[EvaluationRow, ...]
    train: tuple[TrainRow, ...]
    evaluations_done: int
    evaluations_expected: int
    episodes_per_evaluation: int | None = None
    evaluations_non_finite: int = 0
    """done, but with a NaN or infinite return: left out of `evaluations`"""
    evaluations_failed: int = 0
    """not done (a corrupt or missing snapshot): left out of `evaluations`"""


def experiment_results(session: Session, name: str) -> ExperimentResults:
    """Everything a report shows about experiment `name`. Raises NotFoundError if there is none."""
    exp = get_experiment(session, name)
    evaluate = json.loads(exp.evaluate_json)
    summary = experiment_summaries(session, name)[0]
    targets = tuple(
        n
        for (n,) in session.execute(
            select(TargetEnv.name)
            .join(ExperimentTarget, ExperimentTarget.target_env_id == TargetEnv.id)
            .where(ExperimentTarget.experiment_id == exp.id)
            .order_by(TargetEnv.id)
        )
    )
    # the grid's order of targets reads better than insertion order across experiments
    order = {t: i for i, t in enumerate(evaluate.get("targets", []))}
    targets = tuple(sorted(targets, key=lambda t: (order.get(t, len(order)), t)))
    runs = tuple(
        ResultRun(
            id=r.id,
            seed=r.seed,
            algorithm=r.algorithm,
            status=r.status.value,
            config=json.loads(r.config_json),
            experiment=exp.name,
        )
        for r in session.scalars(select(Run).where(Run.experiment_id == exp.id).order_by(Run.id))
    )
    evaluations = tuple(
        EvaluationRow(
            run_id=int(run_id),
            iteration=int(iteration),
            timesteps=int(timesteps),
            target=str(target),
            episodes=int(episodes),
            mean_return=float(cast(float, mean)),  # an ok evaluation has both
            std_return=float(cast(float, std)),
            train_return=None if train_return is None else float(train_return),
            uri=str(uri),
        )
        for run_id, iteration, timesteps, train_return, uri, target, episodes, mean, std in session.execute(
            select(
                Snapshot.run_id,
                Snapshot.iteration,
                Snapshot.timesteps,
                Snapshot.train_return,
                Snapshot.uri,
                TargetEnv.name,
                Evaluation.episodes,
                Evaluation.mean_return,
                Evaluation.std_return,
            )
            .join(Snapshot, Snapshot.id == Evaluation.snapshot_id)
            .join(Run, Run.id == Snapshot.run_id)
            .join(TargetEnv, TargetEnv.id == Evaluation.target_env_id)
            .join(
                ExperimentTarget,
                (ExperimentTarget.experiment_id == exp.id)
                & (ExperimentTarget.target_env_id == Evaluation.target_env_id),
            )
            .where(
                Run.experiment_id == exp.id,
                Snapshot.role == Role.PROTAGONIST,
                Evaluation.status == EvaluationStatus.OK,
                Evaluation.purpose == PROTOCOL,
            )
            .order_by(Snapshot.run_id, TargetEnv.name, Snapshot.iteration)
        )
    )
    columns = [getattr(TrainMetric, c) for c in TRAIN_METRIC_COLUMNS]
    train = tuple(
        TrainRow(
            run_id=int(row[0]),
            iteration=int(row[1]),
            phase=row[2].value if isinstance(row[2], Role) else str(row[2]),
            timesteps=int(row[3]),
            values=cast(dict[str, float | None], dict(zip(TRAIN_METRIC_COLUMNS, row[4:-1], strict=True)))
            | _extra_metrics(row[-1]),
        )
        for row in session.execute(
            select(
                TrainMetric.run_id,
                TrainMetric.iteration,
                TrainMetric.phase,
                TrainMetric.timesteps,
                *columns,
                TrainMetric.extra_json,
            )
            .join(Run, Run.id == TrainMetric.run_id)
            .where(Run.experiment_id == exp.id)
            .order_by(TrainMetric.run_id, TrainMetric.iteration)
        )
    )
    threshold = evaluate.get("threshold")
    return ExperimentResults(
        name=exp.name,
        status=exp.status.value,
        source=exp.source,
        targets=targets,
        groups={g: tuple(m) for g, m in (evaluate.get("groups") or {}).items()},
        threshold=None if threshold is None else float(threshold),
        runs=runs,
        evaluations=evaluations,
        train=train,
        evaluations_done=summary.evaluations_done,
        evaluations_expected=summary.evaluations_expected,
        episodes_per_evaluation=evaluate.get("episodes"),
        evaluations_non_finite=summary.evaluations_non_finite,
        evaluations_failed=summary.evaluations_failed,
    )


@dataclass(frozen=True)
class SnapshotRef:
    """Where one snapshot is: its run, iteration and object-store URI."""

    experiment: str
    run_id: int
    run_key: str
    seed: int
    role: str
    iteration: int
    timesteps: int
    uri: str


def find_snapshot(
    session: Session,
    experiment: str,
    run: str,
    iteration: int | None = None,
    role: Role = Role.PROTAGONIST,
) -> SnapshotRef:
    """The snapshot of `run` (a run id or key) in `experiment` at `iteration` (None: its last one).

    Raises NotFoundError, naming what exists, when there is no such run or snapshot.
    """
    exp = get_experiment(session, experiment)
    runs = session.scalars(select(Run).where(Run.experiment_id == exp.id).order_by(Run.id)).all()
    match = [r for r in runs if r.key == run or str(r.id) == run]
    if not match:
        shown = ", ".join(f"{r.id} ({r.key})" for r in runs[:8]) + (" ..." if len(runs) > 8 else "")
        raise NotFoundError(f"experiment {experiment!r} has no run {run!r}; its runs: {shown or 'none'}")
    r = match[0]
    snapshots = session.scalars(
        select(Snapshot).where(Snapshot.run_id == r.id, Snapshot.role == role).order_by(Snapshot.iteration)
    ).all()
    if not snapshots:
        raise NotFoundError(f"run {r.key!r} has no {role.value} snapshot yet")
    if iteration is None:
        snap = snapshots[-1]
    else:
        found = [s for s in snapshots if s.iteration == iteration]
        if not found:
            its = ", ".join(str(s.iteration) for s in snapshots)
            raise NotFoundError(f"run {r.key!r} has no snapshot at iteration {iteration}; it has {its}")
        snap = found[0]
    return SnapshotRef(
        experiment=exp.name,
        run_id=r.id,
        run_key=r.key,
        seed=r.seed,
        role=role.value,
        iteration=snap.iteration,
        timesteps=snap.timesteps,
        uri=snap.uri,
    )
