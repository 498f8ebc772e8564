"""What `orch status` and `orch resume` know of a study: its trials by state, its best so far."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import select

from db.models import Experiment, ExperimentStatus, TuningStudy
from db.session import Database
from orchestrator.grid_keys import GridLimits
from orchestrator.study_storage import import_optuna, storage_for
from orchestrator.tune_spec import param_label, parse_tune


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
    pruned: int
    failed: int
    best_value: float | None
    best_trial: int | None
    best_iteration: int | None
    best_params: dict[str, Any]
    finished: bool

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
        return (
            f"study {self.name}: {self.complete + self.pruned + self.failed}/{self.n_trials} trials done "
            f"({self.complete} complete, {self.pruned} pruned, {self.failed} failed), "
            f"{self.running} running; "
            f"{best}" + ("; finished" if self.finished else "")
        )


def study_summary(db: Database, experiment: str) -> StudySummary | None:
    """Trials by state and the best so far, read from the study's storage; None if not a study."""
    with db.session() as s:
        row = s.execute(
            select(TuningStudy.spec_yaml, TuningStudy.finished_at)
            .join(Experiment, Experiment.id == TuningStudy.experiment_id)
            .where(Experiment.name == experiment)
        ).first()
    if row is None:
        return None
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
    return StudySummary(
        name=spec.name,
        n_trials=spec.n_trials,
        complete=len(complete),
        running=sum(t.state == state.RUNNING for t in trials),
        pruned=sum(t.state == state.PRUNED for t in trials),
        failed=sum(t.state == state.FAIL for t in trials),
        best_value=None if best is None else float(best.value),
        best_trial=None if best is None else best.number,
        best_iteration=None if best is None else best.user_attrs.get("best_iteration"),
        best_params={} if best is None else dict(best.params),
        finished=row[1] is not None,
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
