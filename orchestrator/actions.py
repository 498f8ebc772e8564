"""What orch's commands do, as functions that return what they did: the `orch` CLI prints it, the Python
API (`import orch`) returns it. One implementation for both.

Each function raises the project's errors (`SpecError`, `BadInputError`, `LeaseHeldError`, ...) on bad
input; the CLI turns them into one line on stderr and an exit code, the API lets them propagate.
Nothing here prints, except the progress a scheduler run here shows on the `Display` it is given.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from orchestrator.errors import BadInputError, SpecError
from orchestrator.settings import Settings

if TYPE_CHECKING:
    from db.queries import ExperimentSummary
    from db.session import Database
    from orchestrator.experiments import ResubmitPlan, Retrain, SubmitOutcome
    from orchestrator.grid.init_from import ResolvedInit
    from orchestrator.grid.spec import GridSpec
    from orchestrator.scheduler.cluster import RayJob
    from orchestrator.scheduler.display import Display
    from orchestrator.tune.spec import TuneSpec

GridInput = str | os.PathLike[str] | Mapping[str, Any]
"""a grid or tune file's path, or the same document as a mapping (what the YAML file would hold)"""

ENDED = ("finished", "failed", "cancelled", "interrupted")
"""an experiment's statuses once nothing works on it any more"""


# --- grid and tune files, from a path or a mapping -----------------------------------------------


def available_algorithms() -> tuple[str, ...]:
    """The training algorithms this version implements."""
    from workers.config import IMPLEMENTED_ALGORITHMS

    return tuple(IMPLEMENTED_ALGORITHMS)


def grid_spec(grid: GridInput) -> GridSpec:
    """A validated grid from its file or from the mapping its file would hold (SpecError if invalid)."""
    from orchestrator.grid.spec import load_grid, parse_grid

    if isinstance(grid, Mapping):
        text = yaml_of(grid, "<grid>")
        return parse_grid(text, "<grid>", base_dir=Path.cwd(), available_algorithms=available_algorithms())
    return load_grid(_path(grid, "grid"), available_algorithms=available_algorithms())


def tune_spec(tune: GridInput) -> TuneSpec:
    """A validated tune file from its path or from the mapping the file would hold."""
    from orchestrator.tune.spec import load_tune, parse_tune

    if isinstance(tune, Mapping):
        text = yaml_of(tune, "<tune>")
        return parse_tune(text, "<tune>", base_dir=Path.cwd(), available_algorithms=available_algorithms())
    return load_tune(_path(tune, "tune"), available_algorithms=available_algorithms())


def _path(value: object, what: str) -> Path:
    if isinstance(value, str | os.PathLike):
        return Path(value)
    raise BadInputError(
        f"a {what} is a file's path or a mapping, not {type(value).__name__}",
        hint=f"pass the {what} file's path, or a dict such as {{'name': ..., 'train': {{...}}}}",
    )


def yaml_of(document: Mapping[str, Any], path: str) -> str:
    """The YAML text of a grid or tune document given as a mapping (it is recorded as the spec's text)."""
    import yaml

    from workers.strict_yaml import MAX_DEPTH

    class Dumper(yaml.SafeDumper):
        """Every value written out: a list used twice in the mapping is not an alias (`*id001`),
        which the strict reader refuses."""

        def ignore_aliases(self, data: Any) -> bool:
            return True

    try:
        plain = _plain(document, MAX_DEPTH)
        return yaml.dump(plain, Dumper=Dumper, sort_keys=False, default_flow_style=False, allow_unicode=True)
    except yaml.YAMLError as exc:
        raise SpecError(path, None, f"cannot be written as YAML: {exc}") from None
    except _TooDeep:
        raise SpecError(path, None, f"nested more than {MAX_DEPTH} levels deep") from None


class _TooDeep(Exception):
    """A mapping nested past what the strict reader takes (or holding itself)."""


def _plain(value: Any, depth: int) -> Any:
    """`value` with tuples as lists, numpy values as Python numbers and lists, paths as strings;
    _TooDeep past `depth` levels."""
    if depth < 0:
        raise _TooDeep
    if isinstance(value, Mapping):
        return {k: _plain(v, depth - 1) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v, depth - 1) for v in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    tolist = getattr(value, "tolist", None)  # a numpy scalar or array as Python numbers and lists
    if callable(tolist) and type(value).__module__ == "numpy":
        return _plain(tolist(), depth - 1)
    return value


# --- submit ----------------------------------------------------------------------------------------


def rounding_notes(spec: GridSpec) -> list[str]:
    """One line per requested total_timesteps that training rounds up to whole iterations."""
    from workers.config import counted_timesteps_of

    seen: dict[tuple[int, int, int], int] = {}
    for r in spec.runs:
        asked = int(r.config["total_timesteps"])
        counted = counted_timesteps_of(r.config)
        if counted * r.total_iterations != asked:
            seen.setdefault((asked, counted * r.total_iterations, r.total_timesteps), counted)
    notes = []
    for (asked, actual, total), per in seen.items():
        n = actual // per
        iterations = f"{n:,} iteration{'' if n == 1 else 's'}"
        if actual == total:
            notes.append(
                f"total_timesteps {asked:,} is rounded up to whole iterations: {actual:,} env steps "
                f"({iterations} of {per:,} steps)"
            )
        else:
            notes.append(
                f"total_timesteps {asked:,} (protagonist steps) is rounded up to whole iterations: "
                f"{actual:,} protagonist env steps ({iterations} of {per:,}), {total:,} env steps in all"
            )
    return notes


@dataclass(frozen=True)
class SubmitPlan:
    """What `orch submit --dry-run` found: submitting would write what this says, and nothing was."""

    database: str
    notes: list[str]
    inits: dict[str, ResolvedInit]
    """the starting snapshot of each new fine-tuned run, by run key"""
    existing: ResubmitPlan | None
    """for a name the database has: which runs would be new and which exist"""

    def to_dict(self) -> dict[str, object]:
        """The dry run's JSON fields beside the grid's estimate."""
        extra: dict[str, object] = {
            "notes": self.notes,
            "database": self.database,
            "exists": self.existing is not None,
        }
        if self.inits:
            extra["init_from"] = {
                key: {"snapshot_id": i.snapshot_id, "origin": i.origin} for key, i in self.inits.items()
            }
        if self.existing is not None:
            extra.update(
                {
                    "new_run_keys": list(self.existing.new),
                    "existing_run_keys": list(self.existing.existing),
                    "new_targets": list(self.existing.new_targets),
                }
            )
        return extra


def plan_submit(spec: GridSpec, settings: Settings) -> SubmitPlan:
    """Check `spec` exactly as submitting it would, against the database if there is one; writes nothing."""
    from orchestrator.experiments import check_inits, plan_resubmit, refuse_changed
    from orchestrator.project import existing_database

    plan = None
    if settings.database_exists():
        database = existing_database(settings)
        try:
            plan = plan_resubmit(database, spec)
            if plan is not None:
                refuse_changed(spec, plan.changed)
            inits = check_inits(database, spec, settings.store_url)
        finally:
            database.dispose()
    else:
        inits = check_inits(None, spec, settings.store_url)
    return SubmitPlan(settings.db_url, rounding_notes(spec), inits, plan)


Cluster = tuple[str, Any]
"""a Ray cluster's job server: its URL and a connected job client"""


def check_cluster(address: str | None, settings: Settings, *, wait: bool) -> Cluster | None:
    """With an address: the cluster's job server, checked to be there (BadInputError if not); else None."""
    if address is None:
        return None
    from orchestrator.scheduler.cluster import check_reachable_settings, connect, normalise_address

    if wait:
        raise BadInputError(
            "--wait runs the scheduler here and --address runs it on the cluster: give one of them",
            hint="with --address, `orch status EXPERIMENT --watch` follows the experiment from here",
        )
    url = normalise_address(address)
    check_reachable_settings(settings)
    return url, connect(url)


def check_store(settings: Settings, cluster: Cluster | None) -> None:
    """A scheduler here needs to write the store (a cluster's scheduler checks it where its runs train)."""
    if cluster is None:
        from db.store import SnapshotStore

        SnapshotStore(settings.store_url).check_writable()


def record_submission(spec: GridSpec, settings: Settings) -> tuple[Database, SubmitOutcome]:
    """Record `spec` (creating the database if there is none): the database and what was added."""
    from db.session import Database
    from orchestrator.experiments import check_inits, record_grid

    if not settings.database_exists():
        check_inits(None, spec, settings.store_url)  # a grid that starts from snapshots needs their database
    database = Database(settings.db_url)
    return database, record_grid(database, spec, store_url=settings.store_url)


# --- starting a scheduler --------------------------------------------------------------------------


@dataclass(frozen=True)
class Started:
    """How an experiment's scheduler was started, and for one that ran here, how it ended."""

    where: str
    """"detached" (a process that outlives this one), "here" (ran in this process) or "cluster" """
    log_path: Path | None = None
    job: RayJob | None = None
    job_started: bool = True
    """for a Ray job: whether its scheduler had started when the call returned"""
    status: str | None = None
    """for a scheduler that ran here: the experiment's status when it stopped"""


def refuse_if_running(database: Database, name: str) -> None:
    """LeaseHeldError if a live scheduler holds the experiment's lease (the scheduler itself checks
    again)."""
    from db.lease import LeaseHeldError, holder
    from db.queries import get_experiment

    with database.session() as s:
        current = holder(s, get_experiment(s, name).id)
    if current is not None and current.alive():
        raise LeaseHeldError(name, current.pid, current.host)


def live_scheduler(database: Database, name: str) -> Any:
    """The experiment's scheduler if it is alive (its `SchedulerInfo`), else None."""
    from db.lease import process_alive
    from db.queries import experiment_summaries

    with database.session() as s:
        sched = experiment_summaries(s, name)[0].scheduler
    if sched is None or not sched.alive:
        return None
    if sched.host == socket.gethostname() and not process_alive(sched.pid):
        return None
    return sched


def start_scheduler(
    database: Database,
    settings: Settings,
    name: str,
    *,
    wait: bool,
    display: Display | None = None,
    train_cpus: int = 1,
    cluster: Cluster | None = None,
    backend: object | None = None,
) -> Started:
    """Start the experiment's scheduler: as a Ray job on `cluster`, here until it ends (`wait`, showing
    its progress on `display`), or detached. LeaseHeldError if one already runs it."""
    refuse_if_running(database, name)
    if cluster is not None:
        from orchestrator.scheduler.cluster import submit_scheduler

        address, client = cluster
        job, started = submit_scheduler(client, address, settings, name, train_cpus=train_cpus)
        return Started("cluster", job=job, job_started=started)
    if not wait:
        from orchestrator.scheduler.daemon import spawn_detached

        return Started("detached", log_path=spawn_detached(settings, name, train_cpus=train_cpus))
    from orchestrator.attached import run_attached

    status, log_path = run_attached(
        database, settings, name, display=display, train_cpus=train_cpus, backend=backend
    )
    return Started("here", log_path=log_path, status=status)


# --- resume, cancel, wait --------------------------------------------------------------------------


@dataclass(frozen=True)
class ResumePlan:
    """What `orch resume` put back in the queue."""

    retrained: list[Retrain]
    runs: int
    """unfinished runs to continue"""
    evaluations: int
    """evaluations to do"""
    study: bool
    """a study with work left (its tuner asks for more trials)"""

    @property
    def nothing_to_do(self) -> bool:
        return self.runs == 0 and self.evaluations == 0 and not self.study


def prepare_resume(
    database: Database, settings: Settings, experiment: str, retrain: Sequence[int] = ()
) -> ResumePlan:
    """Queue the experiment's unfinished work (and train each run in `retrain` again from its last
    snapshot that verifies); LeaseHeldError if a scheduler runs it."""
    from db.store import SnapshotStore
    from orchestrator.experiments import prepare_resume as queue_unfinished
    from orchestrator.experiments import retrain_run
    from orchestrator.tune.status import resume_study

    store = SnapshotStore(settings.store_url)
    retrained = [retrain_run(database, experiment, run_id, store.verify) for run_id in retrain]
    runs, evals = queue_unfinished(database, experiment)
    study = (runs == 0 and evals == 0) and resume_study(database, experiment)
    return ResumePlan(retrained, runs, evals, study)


@dataclass(frozen=True)
class Cancelled:
    """What `orch cancel` did."""

    experiment: str
    status: str
    """the experiment's status before the cancel"""
    runs_stopped: int
    scheduler_pid: int | None
    """the live scheduler that stops its jobs within a few seconds (None: none runs it)"""

    @property
    def changed(self) -> bool:
        return self.status not in ("finished", "cancelled")


def cancel(database: Database, experiment: str) -> Cancelled:
    """Mark the experiment cancelled; a running scheduler sees it and stops its jobs."""
    from orchestrator.experiments import request_cancel

    outcome = request_cancel(database, experiment)
    live = live_scheduler(database, experiment) if outcome.changed else None
    return Cancelled(experiment, outcome.status, outcome.runs_stopped, None if live is None else live.pid)


def ended_status(database: Database, name: str) -> str | None:
    """The experiment's status once it has ended (finished, failed, cancelled or interrupted), else None."""
    from db.queries import experiment_summaries

    for _ in range(2):
        # the summary's queries are not one snapshot on SQLite: a scheduler that stopped between them
        # looks like an interruption, so an end is read twice
        with database.session() as s:
            status = experiment_summaries(s, name)[0].effective_status
        if status not in ENDED:
            return None
    return status


def wait_for(database: Database, name: str, *, timeout: float | None = None, interval: float = 2.0) -> str:
    """Wait until the experiment ends; its status. TimeoutError after `timeout` seconds."""
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        status = ended_status(database, name)
        if status is not None:
            return status
        if deadline is not None and time.monotonic() >= deadline:
            raise TimeoutError(f"experiment {name} has not ended after {timeout:g} s")
        time.sleep(interval if deadline is None else max(0.0, min(interval, deadline - time.monotonic())))


# --- status ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StatusReport:
    """What `orch status` shows: each experiment's summary, its tags and notes, its study if any."""

    summaries: list[ExperimentSummary]
    annotations: dict[int, dict[str, Any]] = field(default_factory=dict)
    """experiment id -> its tags, snapshot tags and notes"""
    studies: dict[str, Any] = field(default_factory=dict)
    """experiment name -> its `StudySummary`, for the studies among them"""

    def documents(self) -> list[dict[str, Any]]:
        """One JSON document per experiment, as `orch status --json` prints them."""
        return [
            {
                **_with_ray_job(x.to_dict()),
                **self.annotations.get(x.id, {"tags": [], "notes": []}),
                **({"study": self.studies[x.name].to_dict()} if x.name in self.studies else {}),
            }
            for x in self.summaries
        ]


def read_status(database: Database, experiment: str | None) -> StatusReport:
    """Every experiment (or one, with its runs): NotFoundError for an unknown one."""
    from db.queries import experiment_summaries

    with database.session() as s:
        summaries = experiment_summaries(s, experiment, with_runs=experiment is not None)
    return StatusReport(
        summaries,
        _annotations(database, [x.id for x in summaries]),
        _studies(database, [x.name for x in summaries]),
    )


def _studies(database: Database, names: list[str]) -> dict[str, Any]:
    """The studies among the experiments; the tuning modules (optuna, scipy) load only if there is one."""
    from sqlalchemy import select

    from db.models import TuningStudy

    with database.session() as s:
        if s.scalar(select(TuningStudy.experiment_id).limit(1)) is None:
            return {}
    from orchestrator.tune.status import study_summaries

    return study_summaries(database, names)


def _with_ray_job(summary: dict[str, Any]) -> dict[str, Any]:
    """The summary's scheduler with the Ray job it runs as (None for a scheduler started otherwise)."""
    from orchestrator.scheduler.cluster import RayJob

    sched = summary.get("scheduler")
    if isinstance(sched, dict):
        job = RayJob.parse(sched.get("log_path"))
        sched["ray_job"] = None if job is None else {"id": job.job_id, "address": job.address}
    return summary


def _annotations(database: Database, experiment_ids: list[int]) -> dict[int, dict[str, Any]]:
    """Tags and notes of each experiment; empty for a database made before they existed."""
    from sqlalchemy import inspect, select

    from db.models import Note, Tag

    if not experiment_ids or not inspect(database.engine).has_table("tags"):
        return {}
    out: dict[int, dict[str, Any]] = {
        i: {"tags": [], "snapshot_tags": {}, "notes": []} for i in experiment_ids
    }
    with database.session() as s:
        for exp_id, snap, name in s.execute(
            select(Tag.experiment_id, Tag.snapshot_id, Tag.name)
            .where(Tag.experiment_id.in_(experiment_ids))
            .order_by(Tag.name)
        ):
            if snap is None:
                out[exp_id]["tags"].append(name)
            else:
                out[exp_id]["snapshot_tags"].setdefault(snap, []).append(name)
        for exp_id, snap, text, created in s.execute(
            select(Note.experiment_id, Note.snapshot_id, Note.text, Note.created_at)
            .where(Note.experiment_id.in_(experiment_ids))
            .order_by(Note.id)
        ):
            out[exp_id]["notes"].append(
                {"snapshot_id": snap, "text": text, "created_at": created.isoformat()}
            )
    return out


# --- tune ------------------------------------------------------------------------------------------


def describe_param(param: Any) -> str:
    """A searched key as the dry run shows it: 'float in [0.01, 0.3], log', 'one of ppo, rarl'."""
    from orchestrator.tune.spec import CategoricalParam, IntParam, param_label

    if isinstance(param, CategoricalParam):
        return "one of " + ", ".join(param_label(c) for c in param.choices)
    kind = "int" if isinstance(param, IntParam) else "float"
    text = f"{kind} in [{param_label(param.low)}, {param_label(param.high)}]"
    if isinstance(param, IntParam) and param.step != 1:
        text += f", step {param.step}"
    return text + (", log" if param.log else "")


def plan_searched(spec: TuneSpec) -> set[str]:
    """The training keys the study searches (the others are fixed for every trial)."""
    return {p.name for p in spec.search}


def tune_plan(spec: TuneSpec, settings: Settings) -> dict[str, Any]:
    """What `orch tune` would do with `spec`, checked exactly as it checks (against the database if
    there is one) and costed at most; writes nothing. The document `orch tune --dry-run --json` prints."""
    from orchestrator.grid.estimate import ConfigRates, base_env, config_rates
    from orchestrator.project import existing_database
    from orchestrator.tune.spec import trial_cost

    exists, summary = False, None
    if settings.database_exists():
        from orchestrator.tune.tuner import check_name

        database = existing_database(settings)
        try:
            exists = check_name(database, spec)
            if exists:
                from orchestrator.tune.status import study_summary

                summary = study_summary(database, spec.name)
        finally:
            database.dispose()
    cost = trial_cost(spec)
    objective, evaluate = spec.objective, spec.evaluate
    validation_steps = (
        spec.n_trials * cost.snapshots * len(spec.validation) * objective.episodes * objective.steps_per_seed
    )
    # every complete trial's chosen snapshot, and the best trial's last and source-best
    heldout_steps = (spec.n_trials + 2) * len(spec.targets) * evaluate.episodes * evaluate.steps_per_seed
    train_steps = spec.n_trials * cost.train_steps
    rates = config_rates(
        spec.fixed,
        (base_env(spec.validation[0]), objective.episodes),
        (base_env(spec.targets[0]), evaluate.episodes),
        settings,
        batch=evaluate.batch,
    )
    validations = spec.n_trials * cost.snapshots * len(spec.validation)
    heldouts = (spec.n_trials + 2) * len(spec.targets)
    train_h = rates.train_s(train_steps) / 3600
    validation_s = ConfigRates.eval_s(
        rates.validation, validations, objective.episodes * objective.steps_per_seed
    )
    heldout_s = ConfigRates.eval_s(rates.heldout, heldouts, evaluate.episodes * evaluate.steps_per_seed)
    eval_h = (validation_s + heldout_s) / 3600
    eval_steps_per_s = (validation_steps + heldout_steps) / (validation_s + heldout_s) if heldout_s else 0.0
    return {
        "experiment": spec.name,
        "source": spec.source,
        "n_trials": spec.n_trials,
        "parallel": spec.parallel,
        "search": {p.name: describe_param(p) for p in spec.search},
        "fixed": {
            k: v for k, v in sorted(spec.fixed.items()) if k != "source" and k not in plan_searched(spec)
        },
        "sampler": spec.sampler_options,
        "pruner": spec.pruner_options,
        "validation": list(spec.validation),
        "targets": list(spec.targets),
        "objective": {
            "metric": objective.metric,
            "threshold": objective.threshold,
            "episodes": objective.episodes,
            "steps_per_seed": objective.steps_per_seed,
            "deterministic": objective.deterministic,
        },
        "evaluate": {
            "episodes": evaluate.episodes,
            "steps_per_seed": evaluate.steps_per_seed,
            "deterministic": evaluate.deterministic,
        },
        "trial_at_most": {
            "iterations": cost.iterations,
            "train_timesteps": cost.train_steps,
            "snapshots": cost.snapshots,
        },
        "train_timesteps_at_most": train_steps,
        "validation_timesteps_at_most": validation_steps,
        "heldout_timesteps_at_most": heldout_steps,
        "train_core_hours": round(train_h, 6),
        "eval_core_hours": round(eval_h, 6),
        "core_hours": round(train_h + eval_h, 6),
        "train_rate_basis": f"{rates.train.detail} (the layout of the fixed keys)",
        "eval_rate_basis": rates.heldout.detail,
        "train_steps_per_s": round(rates.train.steps_per_s),
        "eval_steps_per_s": round(eval_steps_per_s),
        "database": settings.db_url,
        "exists": exists,
        "study": None if summary is None else summary.to_dict(),
        "study_status": None if summary is None else summary.line(),
    }
