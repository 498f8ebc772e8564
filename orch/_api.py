"""The functions of `import orch`: each calls what the matching `orch` command calls
(`orchestrator.actions` and the modules it names) and returns what the command prints."""

from __future__ import annotations

import contextlib
import sys
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from orchestrator import actions
from orchestrator.actions import Cancelled, GridInput, Started
from orchestrator.errors import BadInputError
from orchestrator.project import existing_database, naming_experiment, require_experiment
from orchestrator.settings import Settings

if TYPE_CHECKING:
    import optuna
    import pandas as pd

    from db.session import Database
    from orchestrator.scheduler.display import Display
    from orchestrator.select.jobs import LeftOut
    from orchestrator.select.numbers import CandidateRow, SelectionReport
    from orchestrator.tune.status import StudyResult

DEFAULT_TIMEOUT_S = 60.0
"""how long a query may run, as `orch sql --timeout`'s default"""


def _settings(db: str | None, store: str | None = None) -> Settings:
    return Settings.resolve(db_url=db, store_url=store)


@contextlib.contextmanager
def _display(quiet: bool) -> Iterator[Display]:
    """Progress bars in a notebook or on a terminal, a line per event elsewhere; log records only when
    `quiet`."""
    from orchestrator.scheduler.display import LogDisplay

    if quiet:
        yield LogDisplay()
        return
    from rich.console import Console

    from orchestrator.progress import display_for

    with display_for(Console(file=sys.stdout, highlight=False, soft_wrap=True)) as display:
        yield display


@contextlib.contextmanager
def _reading(settings: Settings) -> Iterator[Database]:
    """The existing database (BadInputError naming the URL if there is none), disposed of after use."""
    database = existing_database(settings)
    try:
        yield database
    finally:
        database.dispose()


# --- submit, resume, cancel, wait, status ----------------------------------------------------------


@dataclass(frozen=True)
class Submission:
    """What `submit` recorded and how its scheduler was started."""

    experiment: str
    database: str
    created: bool
    """whether the experiment is new (else the grid added runs or targets to it, or nothing)"""
    new_runs: int
    existing_runs: int
    new_targets: int
    notes: tuple[str, ...]
    """total_timesteps rounded up to whole iterations, as `orch submit` says"""
    started: str | None
    """"detached", "here" (wait=True), "cluster" (a Ray job), or None: the grid added nothing to do"""
    log_path: str | None = None
    ray_job: str | None = None
    status: str | None = None
    """with wait=True, the experiment's status when its scheduler stopped ("finished", ...)"""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def plan_submit(
    grid: GridInput, *, db: str | None = None, store: str | None = None, train_cpus: int = 1
) -> dict[str, Any]:
    """What submitting `grid` would do, checked exactly as `submit` checks it; writes nothing to the
    database.

    `grid` is a grid file's path or the mapping the file would hold. The document `orch submit
    --dry-run --json` prints: runs, env steps, snapshots, core-hours, the wall time on this machine
    with `train_cpus` CPUs a training job (`wall_time`, and the measured rates it rests on in
    `estimate_basis`), and for an experiment of that name which runs would be new."""
    from orchestrator.grid.estimate import grid_estimate

    spec = actions.grid_spec(grid)
    settings = _settings(db, store)
    plan = actions.plan_submit(spec, settings)
    return {**grid_estimate(spec, settings, train_cpus=train_cpus), **plan.to_dict()}


def submit(
    grid: GridInput,
    *,
    wait: bool = False,
    train_cpus: int = 1,
    address: str | None = None,
    quiet: bool = False,
    db: str | None = None,
    store: str | None = None,
    backend: object | None = None,
) -> Submission:
    """Record an experiment from `grid` (a grid file's path, or the mapping the file would hold) and
    start its work, as `orch submit` does.

    Detached by default (a scheduler process that outlives this one; `wait(name)` waits for it); with
    `wait=True` the scheduler runs here until the experiment ends, showing progress unless `quiet`.
    `address` runs the scheduler on a Ray cluster as a Ray job. `backend` (an
    `orchestrator.scheduler.Backend`) runs a waited-for experiment's jobs elsewhere than on Ray, e.g.
    `InProcessBackend()` in this process. Submitting the same grid again adds nothing."""
    spec = actions.grid_spec(grid)
    settings = _settings(db, store)
    notes = actions.rounding_notes(spec)
    cluster = actions.check_cluster(address, settings, wait=wait)  # before anything is written
    actions.check_store(settings, cluster)
    database, outcome = actions.record_submission(spec, settings)
    try:
        started = None
        if outcome.changed:
            started = _start(database, settings, spec.name, wait, quiet, train_cpus, cluster, backend)
    finally:
        database.dispose()
    return Submission(
        experiment=outcome.experiment,
        database=settings.db_url,
        created=outcome.created,
        new_runs=outcome.new_runs,
        existing_runs=outcome.existing_runs,
        new_targets=outcome.new_targets,
        notes=tuple(notes),
        **_started_fields(started),
    )


def _start(
    database: Database,
    settings: Settings,
    name: str,
    wait: bool,
    quiet: bool,
    train_cpus: int,
    cluster: Any = None,
    backend: object | None = None,
) -> Started:
    with _display(quiet) as display:
        return actions.start_scheduler(
            database,
            settings,
            name,
            wait=wait,
            display=display,
            train_cpus=train_cpus,
            cluster=cluster,
            backend=backend,
        )


def _started_fields(started: Started | None) -> dict[str, Any]:
    if started is None:
        return {"started": None}
    return {
        "started": started.where,
        "log_path": None if started.log_path is None else str(started.log_path),
        "ray_job": None if started.job is None else started.job.job_id,
        "status": started.status,
    }


@dataclass(frozen=True)
class Resumed:
    """What `resume` put back in the queue and how its scheduler was started."""

    experiment: str
    runs: int
    evaluations: int
    retrained: tuple[int, ...]
    """the runs trained again from their last snapshot that verifies (`runs=`)"""
    started: str | None
    """as `Submission.started`; None when nothing was left to do"""
    log_path: str | None = None
    ray_job: str | None = None
    status: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def resume(
    experiment: str,
    *,
    wait: bool = False,
    runs: Sequence[int] = (),
    train_cpus: int = 1,
    address: str | None = None,
    quiet: bool = False,
    db: str | None = None,
    store: str | None = None,
    backend: object | None = None,
) -> Resumed:
    """Continue an experiment's unfinished work after a crash or a cancel, as `orch resume` does;
    `runs` are trained again from before their first snapshot that does not verify."""
    settings = _settings(db, store)
    with _reading(settings) as database:
        with naming_experiment(database, settings, experiment):
            actions.refuse_if_running(database, experiment)
        cluster = actions.check_cluster(address, settings, wait=wait)
        actions.check_store(settings, cluster)
        plan = actions.prepare_resume(database, settings, experiment, runs)
        started = None
        if not plan.nothing_to_do:
            started = _start(database, settings, experiment, wait, quiet, train_cpus, cluster, backend)
    return Resumed(
        experiment,
        plan.runs,
        plan.evaluations,
        tuple(r.run_id for r in plan.retrained),
        **_started_fields(started),
    )


def cancel(experiment: str, *, db: str | None = None) -> Cancelled:
    """Stop an experiment's work, as `orch cancel` does; finished snapshots and evaluations stay."""
    settings = _settings(db)
    with _reading(settings) as database, naming_experiment(database, settings, experiment):
        return actions.cancel(database, experiment)


def wait(
    experiment: str, *, timeout: float | None = None, interval: float = 2.0, db: str | None = None
) -> str:
    """Wait until the experiment ends (its scheduler finished it, or it failed, was cancelled or was
    interrupted) and return that status; TimeoutError after `timeout` seconds."""
    settings = _settings(db)
    with _reading(settings) as database:
        require_experiment(database, settings, experiment)
        return actions.wait_for(database, experiment, timeout=timeout, interval=interval)


def status(experiment: str | None = None, *, db: str | None = None) -> Any:
    """The experiment's status document (a dict), or every experiment's (a list of them): exactly what
    `orch status [EXPERIMENT] --json` prints (runs by state, env steps, evaluations done/expected, the
    scheduler, tags and notes, a study's trials)."""
    settings = _settings(db)
    with _reading(settings) as database, naming_experiment(database, settings, experiment or ""):
        documents = actions.read_status(database, experiment).documents()
    return documents[0] if experiment is not None else documents


# --- tune and select -------------------------------------------------------------------------------


def plan_tune(tune: GridInput, *, db: str | None = None, store: str | None = None) -> dict[str, Any]:
    """What `tune` would do with this tune file (a path or the mapping it would hold), checked as it
    checks it, with its most cost; writes nothing. The document `orch tune --dry-run --json` prints."""
    return actions.tune_plan(actions.tune_spec(tune), _settings(db, store))


def tune(
    tune: GridInput,
    *,
    wait: bool = False,
    train_cpus: int = 1,
    quiet: bool = False,
    db: str | None = None,
    store: str | None = None,
    backend: object | None = None,
) -> StudyResult:
    """Record the study a tune file describes and start its scheduler, as `orch tune` does; a study
    recorded before continues. Returns where it stands: with `wait=True` once it ended, its best trial,
    parameters, chosen snapshot and held-out returns (`.to_dict()` for all of it)."""
    from db.session import Database
    from orchestrator.select.jobs import scheduler_alive
    from orchestrator.tune.status import study_result
    from orchestrator.tune.tuner import record_tune

    spec = actions.tune_spec(tune)
    settings = _settings(db, store)
    database = Database(settings.db_url)
    try:
        record_tune(database, spec)
        result = study_result(database, spec.name)
        if result is not None and not result.summary.finished and not scheduler_alive(database, spec.name):
            _start(database, settings, spec.name, wait, quiet, train_cpus, backend=backend)
            result = study_result(database, spec.name)
    finally:
        database.dispose()
    if result is None:  # record_tune has just written the study's row
        raise RuntimeError(f"study {spec.name} was not recorded")
    return result


def study(experiment: str, *, db: str | None = None) -> optuna.Study:
    """The Optuna study of a tuning experiment (`study.trials_dataframe()` is its trials as a
    DataFrame); BadInputError for an experiment that is not a study."""
    from sqlalchemy import select as select_rows

    from db.models import Experiment, TuningStudy
    from orchestrator.tune.storage import import_optuna, storage_for

    settings = _settings(db)
    with _reading(settings) as database:
        require_experiment(database, settings, experiment)
        with database.session() as s:
            name = s.scalar(
                select_rows(TuningStudy.study_name)
                .join(Experiment, Experiment.id == TuningStudy.experiment_id)
                .where(Experiment.name == experiment)
            )
    if name is None:
        raise BadInputError(
            f"experiment {experiment!r} is not a study", hint="`orch tune TUNE.yaml` records one"
        )
    return import_optuna().load_study(study_name=name, storage=storage_for(settings.db_url))


@dataclass(frozen=True)
class Selection:
    """What `select` found: `report` (every rule's picks per configuration and per run, the rank
    correlations), the snapshots it could not score, and a warning when the experiment still trains."""

    report: SelectionReport
    left_out: tuple[LeftOut, ...]
    partial: str | None

    @property
    def configurations(self) -> pd.DataFrame:
        """One row per configuration and held-out target: each rule's iteration, return and regret."""
        return _picks_frame(self.report.configurations)

    @property
    def runs(self) -> pd.DataFrame:
        """One row per run and held-out target, as `configurations`."""
        return _picks_frame(self.report.runs)

    def to_dict(self) -> dict[str, Any]:
        """The document `orch select --json` prints."""
        return {
            **self.report.to_dict(),
            "left_out": [x.to_dict() for x in self.left_out],
            "partial": self.partial,
        }


def _picks_frame(rows: Sequence[CandidateRow]) -> pd.DataFrame:
    import pandas as pd

    records = []
    for r in rows:
        record: dict[str, Any] = {
            "configuration": r.label,
            "run_ids": list(r.run_ids),
            "target": r.target,
            "validation_score": r.validation_score,
        }
        for rule, p in r.picks.picks.items():
            record[f"{rule}_iteration"] = p.iteration
            record[f"{rule}_return"] = p.target_return
            record[f"{rule}_regret"] = p.regret
        record["rho_validation_target"] = r.picks.validation_vs_target.rho
        records.append(record)
    return pd.DataFrame.from_records(records)


def select(
    experiment: str,
    validation: str | Sequence[str],
    targets: str | Sequence[str],
    *,
    episodes: int = 4,
    by: str = "best",
    quiet: bool = False,
    db: str | None = None,
    store: str | None = None,
    backend: object | None = None,
) -> Selection:
    """Choose snapshots of `experiment` on the validation targets, as `orch select` does: every
    snapshot evaluated there with `episodes` episodes (and on the held-out `targets` with the
    experiment's protocol, where not done yet), then each rule's pick and regret on the held-out
    targets. Targets are names (`"hopper?torso_mass=6"`), a list of them or comma-separated; a warning
    is issued when the experiment is still training."""
    from orchestrator.select.jobs import check_selection, run_selection

    if episodes < 1:
        raise BadInputError(f"episodes must be at least 1 (got {episodes})")
    validation_names, target_names = check_selection(
        [validation] if isinstance(validation, str) else list(validation),
        [targets] if isinstance(targets, str) else list(targets),
        by,
        ("validation", "targets"),
    )
    settings = _settings(db, store)
    with _reading(settings) as database:
        outcome = run_selection(
            database,
            settings,
            experiment,
            validation_names,
            target_names,
            episodes=episodes,
            by=by,
            display_console=None if quiet else _stdout_console(),
            warn=lambda text: warnings.warn(text, stacklevel=4),
            backend=backend,
        )
    return Selection(outcome.report, tuple(outcome.left_out), outcome.partial)


def _stdout_console() -> Any:
    from rich.console import Console

    return Console(file=sys.stdout, highlight=False, soft_wrap=True)


# --- results as DataFrames -------------------------------------------------------------------------


def sql(query: str, *, timeout: float = DEFAULT_TIMEOUT_S, db: str | None = None) -> pd.DataFrame:
    """One read-only query as a DataFrame, through `orch sql`'s reader: any write, ATTACH or pragma
    change is refused (BadInputError) and the query stops after `timeout` seconds."""
    import pandas as pd

    from db.readonly import QueryError, ReadOnlyViolation, stream_readonly_query

    settings = _settings(db)
    existing_database(settings).dispose()  # names the URL when there is none; creates nothing
    try:
        with stream_readonly_query(settings.db_url, query, timeout_s=timeout) as (columns, rows):
            return pd.DataFrame.from_records(list(rows), columns=columns)
    except ReadOnlyViolation as exc:
        raise BadInputError(str(exc)) from exc
    except QueryError as exc:  # the query's own error (or its timeout), with the tables as a hint
        raise BadInputError(str(exc), hint=exc.hint) from exc


def _of_experiment(
    view: str, experiment: str | None, db: str | None, *, where: str = "", order: str = ""
) -> pd.DataFrame:
    """Rows of `view` (of one experiment, checked to exist), as a DataFrame."""
    conditions = [where] if where else []
    if experiment is not None:
        settings = _settings(db)
        with _reading(settings) as database:
            require_experiment(database, settings, experiment)
        conditions.append(f"experiment = {_literal(experiment)}")
    query = f"SELECT * FROM {view}" + (f" WHERE {' AND '.join(conditions)}" if conditions else "")
    return sql(query + (f" ORDER BY {order}" if order else ""), db=db)


def _literal(text: str) -> str:
    """`text` as a SQL string literal."""
    return "'" + text.replace("'", "''") + "'"


def buffer_results(experiment: str | None = None, *, db: str | None = None) -> pd.DataFrame:
    """The `buffer_results` view as a DataFrame: one row per evaluated snapshot and target under the
    experiment's own protocol (run, configuration, iteration, env steps, mean and std return, ...)."""
    return _of_experiment(
        "buffer_results", experiment, db, order="experiment, run_id, role, iteration, target"
    )


def validation_results(
    experiment: str | None = None, *, purpose: str | None = None, db: str | None = None
) -> pd.DataFrame:
    """The `validation_results` view as a DataFrame: the evaluations made with their own budget
    (`orch select`'s "validation" ones, a study's "heldout" ones); `purpose` keeps one kind."""
    where = "" if purpose is None else f"purpose = {_literal(purpose)}"
    return _of_experiment(
        "validation_results", experiment, db, where=where, order="experiment, run_id, iteration, target"
    )


def metrics(experiment: str | None = None, *, db: str | None = None) -> pd.DataFrame:
    """`train_metrics` as a DataFrame, one row per run, iteration and phase (train return, losses,
    entropy, approx KL, clip fraction, clip, lr, steps/s), with the experiment, run key, algorithm and
    seed of each row's run."""
    view = (
        "(SELECT e.name AS experiment, r.key AS run_key, r.algorithm, r.seed, m.* FROM train_metrics m "
        "JOIN runs r ON r.id = m.run_id JOIN experiments e ON e.id = r.experiment_id)"
    )
    return _of_experiment(view, experiment, db, order="experiment, run_id, iteration, phase")


def runs(experiment: str, *, db: str | None = None) -> pd.DataFrame:
    """The experiment's runs as a DataFrame, one row each: id, key, status, progress, attempts, error,
    the snapshot it started from, and every key of its resolved configuration as a column."""
    import pandas as pd

    from db.queries import experiment_summaries

    settings = _settings(db)
    with _reading(settings) as database, naming_experiment(database, settings, experiment):
        with database.session() as s:
            details = experiment_summaries(s, experiment, with_runs=True)[0].run_details
    records = []
    for r in details:
        record: dict[str, Any] = {
            "run_id": r.id,
            "key": r.key,
            "status": r.status,
            "iterations_done": r.iterations_done,
            "total_iterations": r.total_iterations,
            "timesteps_done": r.timesteps_done,
            "total_timesteps": r.total_timesteps,
            "attempts": r.attempts,
            "error": r.error,
            "init_snapshot_id": r.init_snapshot_id,
        }
        record.update({k: v for k, v in r.config.items() if k not in record})
        records.append(record)
    return pd.DataFrame.from_records(records)
