"""Recording experiments and changing their state from the command line (submit, cancel, resume, tag,
note, delete)."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

from sqlalchemy import delete, func, select, update

if TYPE_CHECKING:
    from sqlalchemy.engine import CursorResult
    from sqlalchemy.orm import Session

from db.errors import DatabaseUnavailable, DuplicateError
from db.models import (
    Episode,
    Evaluation,
    EvaluationRequest,
    Experiment,
    ExperimentLease,
    ExperimentStatus,
    ExperimentTarget,
    Note,
    Run,
    RunStatus,
    SchedulerProcess,
    Snapshot,
    Tag,
    TargetEnv,
    TrainMetric,
    TuningStudy,
    TuningTrial,
    forget_starts,
)
from db.queries import get_experiment, pending_evaluations, pending_requests
from db.session import Database
from db.store import SnapshotStore, sha256_of_uri
from db.writes import Unfenced, exclusive, unfenced
from orchestrator import provenance
from orchestrator.errors import BadInputError, SpecError
from orchestrator.grid.additions import add_pending_runs
from orchestrator.grid.init_from import ResolvedInit, resolve_inits
from orchestrator.grid.spec import EvaluateSpec, GridSpec

UNFINISHED = (RunStatus.PENDING, RunStatus.RUNNING, RunStatus.FAILED, RunStatus.CANCELLED)


@dataclass(frozen=True)
class ResubmitPlan:
    """What submitting `grid` again under an existing experiment's name would do."""

    existing: tuple[str, ...]
    """keys of the grid's runs that the experiment has already"""
    new: tuple[str, ...]
    """keys of the grid's runs it would add"""
    new_targets: tuple[str, ...]
    changed: dict[str, tuple[list[object], list[object]]]
    """keys fixed in the experiment whose value the grid changes: key -> (old values, new values)"""


def _values(configs: list[dict[str, object]], key: str) -> list[object]:
    seen: dict[str, object] = {}
    for c in configs:
        if key in c:
            seen.setdefault(json.dumps(c[key], sort_keys=True, default=str), c[key])
    return list(seen.values())


def changed_keys(
    old: list[dict[str, object]], new: list[dict[str, object]]
) -> dict[str, tuple[list[object], list[object]]]:
    """Keys the experiment's runs all share one value of that the new grid no longer has.

    Adding axis values keeps an experiment's results comparable: more seeds, or new values of a key
    the experiment already sweeps, or a fixed key turned into an axis that still holds the old value.
    Changing a fixed key's value would mix two settings under one configuration label.
    """
    out: dict[str, tuple[list[object], list[object]]] = {}
    keys = sorted({k for c in old for k in c} & {k for c in new for k in c} - {"seed"})
    for key in keys:
        before, after = _values(old, key), _values(new, key)
        if len(before) == 1 and json.dumps(before[0], default=str) not in {
            json.dumps(v, default=str) for v in after
        }:
            out[key] = (before, after)
    return out


def plan_resubmit(db: Database, grid: GridSpec) -> ResubmitPlan | None:
    """None when no experiment has the grid's name (or there is no database to look in)."""
    with db.session() as s:
        exp = s.scalar(select(Experiment).where(Experiment.name == grid.name))
        if exp is None:
            return None
        rows = s.execute(select(Run.key, Run.config_json).where(Run.experiment_id == exp.id)).all()
        linked = set(
            s.scalars(
                select(TargetEnv.name)
                .join(ExperimentTarget, ExperimentTarget.target_env_id == TargetEnv.id)
                .where(ExperimentTarget.experiment_id == exp.id)
            )
        )
    keys = {k for k, _ in rows}
    return ResubmitPlan(
        existing=tuple(r.key for r in grid.runs if r.key in keys),
        new=tuple(r.key for r in grid.runs if r.key not in keys),
        new_targets=tuple(t for t in grid.evaluate.targets if t not in linked),
        changed=changed_keys([json.loads(c) for _, c in rows], [r.config for r in grid.runs]),
    )


def refuse_changed(grid: GridSpec, changed: dict[str, tuple[list[object], list[object]]]) -> None:
    if not changed:
        return
    parts = [
        f"{k} {'/'.join(map(_show, old))} there, {'/'.join(map(_show, new))} here"
        for k, (old, new) in changed.items()
    ]
    first = next(iter(changed))
    old_value = _show(changed[first][0][0])
    raise SpecError(
        grid.path,
        f"train.{first}" if len(changed) == 1 else None,
        f"experiment {grid.name!r} already exists with other settings ({'; '.join(parts)})",
        hint=f"use a new name, or keep the old value in the grid ({first}: [{old_value}, ...]) to sweep it",
    )


def _show(value: object) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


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


def check_inits(db: Database | None, grid: GridSpec, store_url: str) -> dict[str, ResolvedInit]:
    """The starting snapshot of each new fine-tuned run of `grid` (`init_from:`), by run key; a bad
    reference is a SpecError naming its key. Reads only (`db` None: there is no database yet)."""
    if not any(r.init_from is not None for r in grid.runs):
        return {}
    if db is None:
        first = next(r.init_from for r in grid.runs if r.init_from is not None)
        assert first is not None
        raise SpecError(
            grid.path,
            f"{first.where}.experiment",
            f"no experiment {first.experiment!r}: there is no database yet",
            hint="submit the source experiment first, or pass the --db that holds it",
        )
    with db.session() as s:
        exp_id = s.scalar(select(Experiment.id).where(Experiment.name == grid.name))
        existing = set(s.scalars(select(Run.key).where(Run.experiment_id == exp_id))) if exp_id else set()
        return resolve_inits(s, [r for r in grid.runs if r.key not in existing], store_url, grid.path)


def record_grid(
    db: Database, grid: GridSpec, *, store_url: str | None = None, study: bool = False
) -> SubmitOutcome:
    """Insert the experiment, its targets and its runs; what already exists is left as it is.

    A grid with `init_from:` needs `store_url` (default: the settings'), to check each starting
    snapshot against its run before anything is written. `study`: the grid is a tuning study's own
    (`orchestrator.tune.tuner.record_tune`); any other grid is refused under a study's name, whose runs
    are its trials. Two submits of one grid at once both succeed: the one that loses the race to
    insert reads what the other wrote, as a submit of an existing grid does.
    """
    if store_url is None and any(r.init_from is not None for r in grid.runs):
        from orchestrator.settings import Settings

        store_url = Settings.resolve().store_url
    inits = check_inits(db, grid, store_url) if store_url is not None else {}
    try:
        return _record(db, grid, inits, study)
    except (DuplicateError, DatabaseUnavailable):  # another submit inserted the same rows meanwhile
        return _record(db, grid, inits, study)


def _record(db: Database, grid: GridSpec, inits: dict[str, ResolvedInit], study: bool) -> SubmitOutcome:
    from workers.envs import parse_target

    with unfenced(db, Unfenced.FIRST_ROWS) as s:
        exp = s.scalar(select(Experiment).where(Experiment.name == grid.name))
        created = exp is None
        if exp is not None and not study and s.get(TuningStudy, exp.id) is not None:
            raise SpecError(
                grid.path,
                "name",
                f"experiment {grid.name!r} is a tuning study: its runs are its trials",
                hint=f"use a new name, or `orch resume {grid.name}` to continue the study",
            )
        if exp is None:
            exp = Experiment(
                name=grid.name,
                spec_yaml=grid.spec_yaml,
                source=grid.source,
                evaluate_json=grid.evaluate.to_json(),
                status=ExperimentStatus.PENDING,
                provenance_json=json.dumps(provenance.collect()),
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
            old_configs = [
                json.loads(c) for c in s.scalars(select(Run.config_json).where(Run.experiment_id == exp.id))
            ]
            refuse_changed(grid, changed_keys(old_configs, [r.config for r in grid.runs]))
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
        add_pending_runs(s, exp, new_runs, inits)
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
    with exclusive(db, name) as s:
        exp = get_experiment(s, name)
        result = s.execute(
            update(Run)
            .where(Run.experiment_id == exp.id, Run.status.in_(UNFINISHED))
            .values(status=RunStatus.PENDING, attempts=0, error=None, stop_status=None, stop_reason=None)
        )
        runs = int(cast("CursorResult[Any]", result).rowcount or 0)  # an UPDATE's result
        evaluations = len(pending_evaluations(s, exp.id)) + len(pending_requests(s, exp.id))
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
    with exclusive(db, name) as s:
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
            gone = select(Snapshot.id).where(Snapshot.run_id == run_id, Snapshot.iteration >= first_bad)
            s.execute(forget_starts(gone.scalar_subquery()))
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


@dataclass(frozen=True)
class CancelOutcome:
    status: str
    """the experiment's status before the cancel"""
    runs_stopped: int

    @property
    def changed(self) -> bool:
        return self.status not in ("finished", "cancelled")


def request_cancel(db: Database, name: str) -> CancelOutcome:
    """Mark the experiment cancelled; a running scheduler sees it and stops its jobs.

    A finished or already cancelled experiment is left as it is.
    """
    with unfenced(db, Unfenced.REQUEST) as s:
        exp = get_experiment(s, name)
        before = exp.status.value
        if exp.status in (ExperimentStatus.FINISHED, ExperimentStatus.CANCELLED):
            return CancelOutcome(before, 0)
        exp.status = ExperimentStatus.CANCELLED
        result = s.execute(
            update(Run)
            .where(Run.experiment_id == exp.id, Run.status.in_((RunStatus.PENDING, RunStatus.RUNNING)))
            .values(status=RunStatus.CANCELLED)
        )
        return CancelOutcome(before, int(cast("CursorResult[Any]", result).rowcount or 0))


# --- tags, notes, deleting ---------------------------------------------------------------------------

TAG_RE = re.compile(r"[A-Za-z0-9_.:-]{1,64}")


def _snapshot_of(s: Session, exp: Experiment, snapshot_id: int | None) -> int | None:
    if snapshot_id is None:
        return None
    found = s.scalar(
        select(Snapshot.id)
        .join(Run, Run.id == Snapshot.run_id)
        .where(Snapshot.id == snapshot_id, Run.experiment_id == exp.id)
    )
    if found is None:
        raise BadInputError(
            f"experiment {exp.name!r} has no snapshot {snapshot_id}",
            hint='`orch sql "SELECT snapshot_id, run_id, iteration FROM buffer_results '
            f"WHERE experiment='{exp.name}'\"` lists them",
        )
    return int(found)


def set_tags(
    db: Database, name: str, tags: list[str], *, snapshot_id: int | None = None, remove: bool = False
) -> list[str]:
    """Add (or remove) tags on an experiment or one of its snapshots; the tags it has afterwards."""
    for tag in tags:
        if not TAG_RE.fullmatch(tag):
            raise BadInputError(f"bad tag {tag[:80]!r}", hint="a tag is 1-64 letters, digits, and _ . : -")
    with unfenced(db, Unfenced.ANNOTATION) as s:
        exp = get_experiment(s, name)
        snap = _snapshot_of(s, exp, snapshot_id)
        where = (Tag.experiment_id == exp.id) & (
            Tag.snapshot_id.is_(None) if snap is None else Tag.snapshot_id == snap
        )
        have = set(s.scalars(select(Tag.name).where(where)))
        if remove:
            s.execute(delete(Tag).where(where, Tag.name.in_(tags)))
            return sorted(have - set(tags))
        s.add_all(
            Tag(experiment_id=exp.id, snapshot_id=snap, name=t) for t in dict.fromkeys(tags) if t not in have
        )
        return sorted(have | set(tags))


def add_note(db: Database, name: str, text: str, *, snapshot_id: int | None = None) -> None:
    if not text.strip():
        raise BadInputError("the note is empty")
    with unfenced(db, Unfenced.ANNOTATION) as s:
        exp = get_experiment(s, name)
        s.add(Note(experiment_id=exp.id, snapshot_id=_snapshot_of(s, exp, snapshot_id), text=text.strip()))


@dataclass(frozen=True)
class DeletePlan:
    experiment: str
    runs: int
    snapshots: int
    evaluations: int
    objects: tuple[str, ...]
    """store objects (URIs) only this experiment's snapshots name: deleted with it"""
    shared: int
    """objects this experiment's snapshots name that another experiment's snapshots name too: kept"""


def plan_delete(db: Database, name: str) -> DeletePlan:
    with db.session() as s:
        exp = get_experiment(s, name)
        runs = s.scalar(select(func.count()).select_from(Run).where(Run.experiment_id == exp.id)) or 0
        mine = s.execute(
            select(Snapshot.sha256, Snapshot.uri)
            .join(Run, Run.id == Snapshot.run_id)
            .where(Run.experiment_id == exp.id)
        ).all()
        evaluations = (
            s.scalar(
                select(func.count())
                .select_from(Evaluation)
                .join(Snapshot, Snapshot.id == Evaluation.snapshot_id)
                .join(Run, Run.id == Snapshot.run_id)
                .where(Run.experiment_id == exp.id)
            )
            or 0
        )
        shas = {sha for sha, _ in mine}
        elsewhere = (
            set(
                s.scalars(
                    select(Snapshot.sha256)
                    .join(Run, Run.id == Snapshot.run_id)
                    .where(Run.experiment_id != exp.id, Snapshot.sha256.in_(shas))
                )
            )
            if shas
            else set()
        )
        other_starts = {  # objects other experiments' fine-tuned runs start from
            sha
            for uri in s.scalars(
                select(Run.init_uri).where(Run.experiment_id != exp.id, Run.init_uri.is_not(None))
            )
            if uri and (sha := sha256_of_uri(uri))
        }
        elsewhere |= shas & other_starts
        # Objects this experiment's fine-tuned runs start from, kept when their own experiment was
        # deleted: once no snapshot and no other run names them, they go with this experiment.
        my_starts = {
            sha: uri
            for uri in s.scalars(
                select(Run.init_uri).where(Run.experiment_id == exp.id, Run.init_uri.is_not(None))
            )
            if uri and (sha := sha256_of_uri(uri)) and sha not in shas
        }
        named = (
            set(s.scalars(select(Snapshot.sha256).where(Snapshot.sha256.in_(list(my_starts)))))
            if my_starts
            else set()
        )
        orphans = set(my_starts) - named - other_starts
    uris = {sha: uri for sha, uri in mine} | my_starts
    return DeletePlan(
        experiment=name,
        runs=int(runs),
        snapshots=len(mine),
        evaluations=int(evaluations),
        objects=tuple(sorted(uris[sha] for sha in (shas - elsewhere) | orphans)),
        shared=len(shas & elsewhere),
    )


def delete_experiment(db: Database, store: SnapshotStore, plan: DeletePlan) -> int:
    """Delete the experiment's rows (runs, snapshots, evaluations, episodes, metrics, tags, notes, scheduler
    records), then the store objects no other experiment names; the number of objects removed.

    Rows go first: an object left behind by a failure afterwards is unreferenced and harmless. A
    tuning study's Optuna study goes with its experiment, after the rows.
    """
    with exclusive(db, plan.experiment) as s:
        exp = get_experiment(s, plan.experiment)
        study = s.get(TuningStudy, exp.id)
        study_name = study.study_name if study is not None else None
        run_ids = select(Run.id).where(Run.experiment_id == exp.id).scalar_subquery()
        snap_ids = select(Snapshot.id).where(Snapshot.run_id.in_(run_ids)).scalar_subquery()
        eval_ids = select(Evaluation.id).where(Evaluation.snapshot_id.in_(snap_ids)).scalar_subquery()
        # explicit, child tables first: the same on every backend, whatever its foreign-key settings
        s.execute(delete(Episode).where(Episode.evaluation_id.in_(eval_ids)))
        s.execute(delete(Evaluation).where(Evaluation.snapshot_id.in_(snap_ids)))
        s.execute(delete(EvaluationRequest).where(EvaluationRequest.experiment_id == exp.id))
        s.execute(delete(Tag).where(Tag.experiment_id == exp.id))
        s.execute(delete(Note).where(Note.experiment_id == exp.id))
        s.execute(delete(TuningTrial).where(TuningTrial.experiment_id == exp.id))
        s.execute(delete(TuningStudy).where(TuningStudy.experiment_id == exp.id))
        s.execute(forget_starts(snap_ids))
        s.execute(delete(Snapshot).where(Snapshot.run_id.in_(run_ids)))
        s.execute(delete(TrainMetric).where(TrainMetric.run_id.in_(run_ids)))
        s.execute(delete(Run).where(Run.experiment_id == exp.id))
        s.execute(delete(SchedulerProcess).where(SchedulerProcess.experiment_id == exp.id))
        s.execute(delete(ExperimentLease).where(ExperimentLease.experiment_id == exp.id))
        s.execute(delete(ExperimentTarget).where(ExperimentTarget.experiment_id == exp.id))
        s.execute(delete(Experiment).where(Experiment.id == exp.id))
        still = (
            set(s.scalars(select(Snapshot.uri).where(Snapshot.uri.in_(plan.objects))))
            | set(s.scalars(select(Run.init_uri).where(Run.init_uri.in_(plan.objects))))
            if plan.objects
            else set()
        )
    if study_name is not None:
        from orchestrator.tune.storage import delete_optuna_study

        delete_optuna_study(db.url, study_name)
    removed = 0
    for uri in plan.objects:
        if uri not in still and store.delete(uri):
            removed += 1
    return removed
