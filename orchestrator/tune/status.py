"""What `orch status` and `orch resume` know of a study: its trials by state, its best so far."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from sqlalchemy import select

from db.models import Experiment, ExperimentStatus, Run, RunStatus, TuningStudy, TuningTrial
from db.session import Database
from orchestrator.grid.keys import GridLimits
from orchestrator.tune.spec import param_label, parse_tune
from orchestrator.tune.storage import import_optuna, storage_for

if TYPE_CHECKING:
    from db.selection import SnapshotReturns


def resume_study(db: Database, experiment: str) -> bool:
    """Whether `experiment` is a study with work left (then it is marked pending for its scheduler)."""
    with db.session() as s:
        row = s.execute(
            select(TuningStudy.finished_at, Experiment)
            .join(Experiment, Experiment.id == TuningStudy.experiment_id)
            .where(Experiment.name == experiment)
        ).first()
        if row is None or row[0] is not None:
            return False
        row[1].status = ExperimentStatus.PENDING
        return True


@dataclass(frozen=True)
class StudySummary:
    name: str
    n_trials: int
    complete: int
    running: int
    """trials whose run trains or waits to (a cancelled experiment's are `cancelled` instead)"""
    pruned: int
    failed: int
    best_value: float | None
    best_trial: int | None
    best_iteration: int | None
    best_params: dict[str, Any]
    finished: bool
    cancelled: int = 0
    """trials left unfinished by `orch cancel` (their runs cancelled): `orch resume` continues them"""

    def to_dict(self) -> dict[str, object]:
        return dict(self.__dict__)

    def line(self) -> str:
        best = (
            "no trial complete yet"
            if self.best_value is None
            else f"best {self.best_value:.4g} (trial {self.best_trial}, iteration {self.best_iteration}: "
            + ", ".join(f"{k}={param_label(v)}" for k, v in self.best_params.items())
            + ")"
        )
        cancelled = ""
        if self.cancelled:
            cancelled = f", {self.cancelled} cancelled (`orch resume {self.name}` continues them)"
        return (
            f"study {self.name}: {self.complete + self.pruned + self.failed}/{self.n_trials} trials done "
            f"({self.complete} complete, {self.pruned} pruned, {self.failed} failed), "
            f"{self.running} running{cancelled}; "
            f"{best}" + ("; finished" if self.finished else "")
        )


def study_summary(db: Database, experiment: str) -> StudySummary | None:
    """Trials by state and the best so far, read from the study's storage; None if not a study.

    A trial Optuna still has running whose run was cancelled (`orch cancel`) counts as cancelled."""
    with db.session() as s:
        row = s.execute(
            select(TuningStudy.spec_yaml, TuningStudy.finished_at, TuningStudy.experiment_id)
            .join(Experiment, Experiment.id == TuningStudy.experiment_id)
            .where(Experiment.name == experiment)
        ).first()
        if row is None:
            return None
        stopped = set(
            s.scalars(
                select(TuningTrial.trial_number)
                .join(Run, Run.id == TuningTrial.run_id)
                .where(TuningTrial.experiment_id == row[2], Run.status == RunStatus.CANCELLED)
            )
        )
    spec = parse_tune(row[0], f"<study {experiment}>", limits=GridLimits.none())
    optuna = import_optuna()
    state = optuna.trial.TrialState
    try:
        trials = optuna.load_study(study_name=spec.name, storage=storage_for(db.url)).get_trials(
            deepcopy=False
        )
    except KeyError:  # the experiment's rows without Optuna's (a tune that failed half-way): no trials
        trials = []
    complete = [t for t in trials if t.state == state.COMPLETE]
    best = max(complete, key=lambda t: (t.value, -t.number)) if complete else None
    running = [t for t in trials if t.state == state.RUNNING]
    cancelled = sum(t.number in stopped for t in running)
    return StudySummary(
        name=spec.name,
        n_trials=spec.n_trials,
        complete=len(complete),
        running=len(running) - cancelled,
        pruned=sum(t.state == state.PRUNED for t in trials),
        failed=sum(t.state == state.FAIL for t in trials),
        best_value=None if best is None else float(best.value),
        best_trial=None if best is None else best.number,
        best_iteration=None if best is None else best.user_attrs.get("best_iteration"),
        best_params={} if best is None else dict(best.params),
        finished=row[1] is not None,
        cancelled=cancelled,
    )


def study_summaries(db: Database, experiments: list[str]) -> dict[str, StudySummary]:
    """The studies among `experiments` (optuna is imported only if there is one)."""
    with db.session() as s:
        names = set(
            s.scalars(
                select(Experiment.name)
                .join(TuningStudy, TuningStudy.experiment_id == Experiment.id)
                .where(Experiment.name.in_(experiments))
            )
        )
    out = {}
    for name in experiments:
        if name in names:
            summary = study_summary(db, name)
            if summary is not None:
                out[name] = summary
    return out


def chosen_snapshots(snaps: list[SnapshotReturns], iteration: int | None) -> dict[str, SnapshotReturns]:
    """The chosen run's snapshots that go to the held-out targets at the end: "chosen" (its snapshot at
    the chosen iteration), "last" and "source-best" (best training return), where it has them."""
    if not snaps:
        return {}
    picks = {
        "chosen": next((x for x in snaps if x.iteration == iteration), None),
        "last": snaps[-1],
        "source-best": max(
            (x for x in snaps if x.train_return is not None),
            key=lambda x: x.train_return or 0.0,
            default=None,
        ),
    }
    return {label: x for label, x in picks.items() if x is not None}


@dataclass(frozen=True)
class HeldOut:
    """One of the chosen run's snapshots with its returns on the held-out targets."""

    label: str
    """"chosen", "last" or "source-best" """
    snapshot_id: int
    iteration: int
    returns: dict[str, float]
    """held-out target -> mean return (a target not evaluated yet is absent)"""

    def mean_over(self, targets: tuple[str, ...]) -> float | None:
        """The mean return over `targets` once every one has a finite return, else None."""
        values = [self.returns.get(t) for t in targets]
        if not targets or any(v is None or not math.isfinite(v) for v in values):
            return None
        return sum(v for v in values if v is not None) / len(targets)


@dataclass(frozen=True)
class StudyResult:
    """Where a study ended up: the best trial, its parameters, the chosen snapshot and its held-out
    returns (with the chosen run's last and source-best snapshots for comparison)."""

    summary: StudySummary
    validation: tuple[str, ...]
    targets: tuple[str, ...]
    """the held-out targets"""
    chosen_run_id: int | None
    """the best trial's run (chosen once the study finished)"""
    chosen_iteration: int | None
    snapshots: tuple[HeldOut, ...]

    @property
    def chosen(self) -> HeldOut | None:
        return next((x for x in self.snapshots if x.label == "chosen"), None)

    def to_dict(self) -> dict[str, object]:
        chosen = self.chosen
        return {
            "study": self.summary.to_dict(),
            "validation": list(self.validation),
            "targets": list(self.targets),
            "chosen_run_id": self.chosen_run_id,
            "chosen_iteration": self.chosen_iteration,
            "chosen_snapshot_id": None if chosen is None else chosen.snapshot_id,
            "heldout_return": None if chosen is None else chosen.mean_over(self.targets),
            "snapshots": [
                {
                    "label": x.label,
                    "snapshot_id": x.snapshot_id,
                    "iteration": x.iteration,
                    "returns": x.returns,
                    "mean": x.mean_over(self.targets),
                }
                for x in self.snapshots
            ],
        }


def study_result(db: Database, experiment: str) -> StudyResult | None:
    """The study's result as it stands (a finished study's chosen snapshot with its held-out returns);
    None for an experiment that is not a study."""
    from db.models import HELDOUT
    from db.selection import run_snapshot_returns

    summary = study_summary(db, experiment)
    if summary is None:
        return None
    with db.session() as s:
        row = s.execute(
            select(
                TuningStudy.spec_yaml,
                TuningStudy.chosen_run_id,
                TuningStudy.chosen_iteration,
                TuningStudy.experiment_id,
            )
            .join(Experiment, Experiment.id == TuningStudy.experiment_id)
            .where(Experiment.name == experiment)
        ).one()
        spec = parse_tune(row[0], f"<study {experiment}>", limits=GridLimits.none())
        run_id, iteration = row[1], row[2]
        if run_id is None and summary.best_trial is not None:  # not finished: the best trial so far
            trial = s.get(TuningTrial, (row[3], summary.best_trial))
            run_id = None if trial is None else trial.run_id
            iteration = summary.best_iteration
        snaps = (
            run_snapshot_returns(s, [run_id], spec.targets, purpose=HELDOUT).get(run_id, [])
            if run_id is not None
            else []
        )
    held = tuple(
        HeldOut(label, x.snapshot_id, x.iteration, dict(x.returns))
        for label, x in chosen_snapshots(snaps, iteration).items()
    )
    return StudyResult(summary, spec.validation, spec.targets, run_id, iteration, held)
