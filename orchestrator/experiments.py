"""Recording experiments and changing their state from the command line (submit, cancel, resume)."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass

from sqlalchemy import delete, select, update

from db.models import (
    Experiment,
    ExperimentStatus,
    ExperimentTarget,
    Run,
    RunStatus,
    Snapshot,
    TargetEnv,
    TrainMetric,
)
from db.queries import get_experiment, pending_evaluations
from db.session import Database
from orchestrator.errors import BadInputError, SpecError
from orchestrator.spec import EvaluateSpec, GridSpec

UNFINISHED = (RunStatus.PENDING, RunStatus.RUNNING, RunStatus.FAILED, RunStatus.CANCELLED)


@dataclass(frozen=True)
class SubmitOutcome:
    experiment: str
    created: bool
    new_runs: int
    existing_runs: int
    new_targets: int

    @property
    def changed(self) -> bool:
        return self.created or self.new_runs > 0 or self.new_targets > 0


def record_grid(db: Database, grid: GridSpec) -> SubmitOutcome:
    """Insert the experiment, its targets and its runs; what already exists is left as it is."""
    from workers.envs import parse_target

    with db.session() as s:
        exp = s.scalar(select(Experiment).where(Experiment.name == grid.name))
        created = exp is None
        if exp is None:
            exp = Experiment(
                name=grid.name,
                spec_yaml=grid.spec_yaml,
                source=grid.source,
                evaluate_json=grid.evaluate.to_json(),
                status=ExperimentStatus.PENDING,
            )
            s.add(exp)
            s.flush()
        else:
            if exp.source != grid.source:
                raise SpecError(
                    grid.path,
                    "source",
                    f"experiment {grid.name!r} already exists with source {exp.source!r}",
                    hint="use a new name for a different source env",
                )
            old = EvaluateSpec.from_json(exp.evaluate_json)
            if not old.same_protocol(grid.evaluate):
                raise SpecError(
                    grid.path,
                    "evaluate",
                    f"experiment {grid.name!r} already exists with another evaluation protocol "
                    f"(episodes {old.episodes}, steps_per_seed {old.steps_per_seed}, "
                    f"deterministic {old.deterministic})",
                    hint="use a new name, or keep episodes/steps_per_seed/deterministic as they were",
                )
            merged = EvaluateSpec(
                episodes=old.episodes,
                steps_per_seed=old.steps_per_seed,
                deterministic=old.deterministic,
                targets=tuple(dict.fromkeys(old.targets + grid.evaluate.targets)),
                groups={**old.groups, **grid.evaluate.groups},
                threshold=grid.evaluate.threshold if grid.evaluate.threshold is not None else old.threshold,
                batch=grid.evaluate.batch,
            )
            exp.evaluate_json = merged.to_json()
            if grid.spec_yaml != exp.spec_yaml:
                exp.spec_yaml = grid.spec_yaml

        known_targets = {
            t.name: t for t in s.scalars(select(TargetEnv).where(TargetEnv.name.in_(grid.evaluate.targets)))
        }
        linked = set(
            s.scalars(select(ExperimentTarget.target_env_id).where(ExperimentTarget.experiment_id == exp.id))
        )
        new_targets = 0
        for name in grid.evaluate.targets:
            target = known_targets.get(name)
            if target is None:
                spec = parse_target(name)
                target = TargetEnv(name=name, base=spec.base, params_json=json.dumps(dict(spec.params)))
                s.add(target)
                s.flush()
            if target.id not in linked:
                s.add(ExperimentTarget(experiment_id=exp.id, target_env_id=target.id))
                linked.add(target.id)
                new_targets += 1

        existing = set(s.scalars(select(Run.key).where(Run.experiment_id == exp.id)))
        new_runs = [r for r in grid.runs if r.key not in existing]
        s.add_all(
            Run(
                experiment_id=exp.id,
                key=r.key,
                algorithm=r.algorithm,
                clip=r.clip,
                seed=r.seed,
                config_json=json.dumps(r.config, sort_keys=True),
                status=RunStatus.PENDING,
                total_iterations=r.total_iterations,
                total_timesteps=r.total_timesteps,
                planned_snapshots=r.snapshots,
            )
            for r in new_runs
        )
        if (new_runs or new_targets) and exp.status in (ExperimentStatus.FINISHED, ExperimentStatus.FAILED):
            exp.status = ExperimentStatus.PENDING
        return SubmitOutcome(
            experiment=grid.name,
            created=created,
            new_runs=len(new_runs),
            existing_runs=len(grid.runs) - len(new_runs),
            new_targets=new_targets if not created else 0,
        )


def prepare_resume(db: Database, name: str) -> tuple[int, int]:
    """Put every unfinished run back in the queue; (runs to train, evaluations to do).

    With nothing left to do the experiment is marked finished.
    """
    with db.session() as s:
        exp = get_experiment(s, name)
        result = s.execute(
            update(Run)
            .where(Run.experiment_id == exp.id, Run.status.in_(UNFINISHED))
            .values(status=RunStatus.PENDING, attempts=0, error=None)
        )
        runs = int(result.rowcount or 0)
        evaluations = len(pending_evaluations(s, exp.id))
        exp.status = ExperimentStatus.PENDING if runs or evaluations else ExperimentStatus.FINISHED
        return runs, evaluations


@dataclass(frozen=True)
class Retrain:
    """What `retrain_run` did to one run."""

    run_id: int
    from_iteration: int
    """the snapshot training restarts after (0: from scratch)"""
    dropped: tuple[str, ...]
    """why each dropped snapshot did not verify (its later snapshots go with it)"""


def retrain_run(db: Database, name: str, run_id: int, verify: Callable[[str], str | None]) -> Retrain:
    """Put run `run_id` of experiment `name` back in the queue, even if it finished, to be trained
    again from its last snapshot before the first one that does not verify (`verify(uri)`: None when
    the object is sound, else why not). That snapshot and every later one (with their evaluations
    and metrics) are dropped, so training writes them again and they are evaluated again."""
    with db.session() as s:
        exp = get_experiment(s, name)
        run = s.get(Run, run_id)
        if run is None or run.experiment_id != exp.id:
            raise BadInputError(
                f"experiment {name} has no run {run_id}", hint=f"`orch status {name}` lists its runs"
            )
        snaps = list(
            s.scalars(select(Snapshot).where(Snapshot.run_id == run_id).order_by(Snapshot.iteration))
        )
        bad = next(((snap, why) for snap in snaps if (why := verify(snap.uri)) is not None), None)
        dropped: tuple[str, ...] = ()
        if bad is not None:
            first_bad = bad[0].iteration
            dropped = tuple(
                f"{snap.role.value} snapshot {snap.id} at iteration {snap.iteration}: {why}"
                for snap in snaps
                if snap.iteration >= first_bad and (why := verify(snap.uri)) is not None
            )
            s.execute(delete(Snapshot).where(Snapshot.run_id == run_id, Snapshot.iteration >= first_bad))
            s.execute(
                delete(TrainMetric).where(TrainMetric.run_id == run_id, TrainMetric.iteration >= first_bad)
            )
            run.status = RunStatus.PENDING
            run.finished_at = None
        elif run.status in UNFINISHED:
            run.status = RunStatus.PENDING
        if run.status == RunStatus.PENDING:
            run.attempts = 0
            run.error = None
            exp.status = ExperimentStatus.PENDING
        kept = [snap.iteration for snap in snaps if bad is None or snap.iteration < bad[0].iteration]
        return Retrain(run_id, max(kept, default=0), dropped)


def request_cancel(db: Database, name: str) -> int:
    """Mark the experiment cancelled; a running scheduler sees it and stops its jobs."""
    with db.session() as s:
        exp = get_experiment(s, name)
        exp.status = ExperimentStatus.CANCELLED
        result = s.execute(
            update(Run)
            .where(Run.experiment_id == exp.id, Run.status.in_((RunStatus.PENDING, RunStatus.RUNNING)))
            .values(status=RunStatus.CANCELLED)
        )
        return int(result.rowcount or 0)
