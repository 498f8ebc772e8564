"""Tuning: an Optuna study whose trials are runs of one experiment, driven from inside its scheduler.

The study lives in the experiment's database through Optuna's RDB storage (`optuna-dashboard
ORCH_DB_URL` shows it). A tuning experiment evaluates every snapshot on the *validation* targets with
the validation budget (that is its evaluation protocol); the held-out targets see only the snapshots
chosen at the end. The `Tuner` is a scheduler hook: the scheduler calls it in its own process, and it
writes only under the scheduler's lease: its rows through `ctl.write()` and `ctl.add_runs`, the
study's through a storage that confirms the lease before each write (`fenced_storage_for`). So a
tuner whose scheduler lost the experiment to another one writes nothing.

Ask-and-tell: the tuner asks the study for a trial, adds its configuration as a run (`add_runs`),
reports each snapshot's validation return as the trial's intermediate value at step = iteration,
stops the run when the pruner says so (`request_stop`), and tells the study the objective when the run
has finished and every snapshot is validated. The snapshot iteration is part of what is chosen: a
trial's `best_iteration` user attribute. Everything the tuner knows is in the database, so a restarted
scheduler continues the study: a trial is never asked twice, and `n_trials` counts all trials ever asked.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select

from db.models import HELDOUT, PROTOCOL, Experiment, Run, RunStatus, TuningStudy, TuningTrial, utcnow
from db.selection import SnapshotReturns, run_snapshot_returns
from db.session import Database
from db.writes import Unfenced, unfenced
from orchestrator.errors import SpecError
from orchestrator.grid.keys import GridLimits
from orchestrator.grid.spec import EvaluateSpec, GridSpec, run_key
from orchestrator.scheduler.hooks import BaseHook
from orchestrator.select.rules import choose, validation_score
from orchestrator.tune.spec import MAX_SEED, CategoricalParam, FloatParam, IntParam, TuneSpec, parse_tune
from orchestrator.tune.storage import fenced_storage_for, import_optuna, storage_for

log = logging.getLogger("orch.tuning")

SYNC_EVERY_S = 10.0
"""how often the tuner looks at the study with nothing new (every result makes it look at the next tick):
for a finished run whose last evaluations failed, and the held-out step, to go on after STALL_S"""
ASKS_PER_SYNC = 64
"""rounds of asking and telling in one sync at most (see `Tuner.sync`)"""
STALL_S = 600.0
"""how long a finished run may wait for its last validation results (or the study for its held-out ones)
before the tuner goes on with what it has: an evaluation that failed is not waited for forever"""


def make_sampler(spec: TuneSpec, asked: int) -> Any:
    """The tune file's sampler for a study that has `asked` trials already.

    A seeded sampler draws the same sequence every time it is built, so a resumed study would repeat
    its first trials' parameters: it is seeded with `seed + asked` instead (the file's seed itself for a
    new study, so a study is reproducible from its file). CMA-ES keeps its search state in the study's
    storage, so a resumed one goes on from where it was; its categorical keys (CMA-ES samples numbers
    only) are drawn by a random sampler seeded the same way."""
    optuna = import_optuna()
    seed = (spec.sampler_seed + asked) % (MAX_SEED + 1)
    startup = {} if spec.sampler_startup_trials is None else {"n_startup_trials": spec.sampler_startup_trials}
    if spec.sampler == "tpe":
        return optuna.samplers.TPESampler(seed=seed, **startup)
    if spec.sampler == "cmaes":
        return optuna.samplers.CmaEsSampler(
            seed=seed,
            independent_sampler=optuna.samplers.RandomSampler(seed=seed),
            warn_independent_sampling=False,
            **startup,
        )
    return optuna.samplers.RandomSampler(seed=seed)


def make_pruner(spec: TuneSpec) -> Any:
    """The tune file's pruner. A trial's steps are its snapshots' iterations, so the halving pruners'
    resources are iterations."""
    optuna = import_optuna()
    if spec.pruner == "median":
        return optuna.pruners.MedianPruner(
            n_startup_trials=spec.pruner_startup_trials, n_warmup_steps=spec.pruner_warmup_steps
        )
    if spec.pruner == "successive_halving":
        return optuna.pruners.SuccessiveHalvingPruner(
            min_resource="auto" if spec.pruner_min_resource is None else spec.pruner_min_resource,
            reduction_factor=spec.pruner_reduction_factor,
            min_early_stopping_rate=spec.pruner_min_early_stopping_rate,
        )
    if spec.pruner == "hyperband":
        return optuna.pruners.HyperbandPruner(
            min_resource=spec.pruner_min_resource or 1,
            max_resource="auto" if spec.pruner_max_resource is None else spec.pruner_max_resource,
            reduction_factor=spec.pruner_reduction_factor,
        )
    return optuna.pruners.NopPruner()


def open_study(spec: TuneSpec, storage: Any) -> Any:
    """The study (created if new) with the sampler and pruner the tune file asks for."""
    optuna = import_optuna()
    study = optuna.create_study(
        study_name=spec.name,
        storage=storage,
        direction="maximize",
        sampler=make_sampler(spec, 0),
        pruner=make_pruner(spec),
        load_if_exists=True,
    )
    asked = len(study.get_trials(deepcopy=False))
    if asked:
        study.sampler = make_sampler(spec, asked)
    return study


def suggest(trial: Any, spec: TuneSpec) -> dict[str, Any]:
    """A trial's sampled training keys."""
    params: dict[str, Any] = {}
    for p in spec.search:
        if isinstance(p, FloatParam):
            params[p.name] = trial.suggest_float(p.name, p.low, p.high, log=p.log)
        elif isinstance(p, IntParam):
            params[p.name] = trial.suggest_int(p.name, p.low, p.high, step=p.step, log=p.log)
        elif isinstance(p, CategoricalParam):
            params[p.name] = trial.suggest_categorical(p.name, list(p.choices))
    return params


def validation_protocol(spec: TuneSpec) -> EvaluateSpec:
    """What every snapshot of a tuning experiment is evaluated with: the validation targets and budget."""
    o = spec.objective
    return EvaluateSpec(
        episodes=o.episodes,
        steps_per_seed=o.steps_per_seed,
        deterministic=o.deterministic,
        targets=spec.validation,
        threshold=o.threshold,
        batch=spec.evaluate.batch,
    )


@dataclass(frozen=True)
class TuneOutcome:
    experiment: str
    created: bool
    trials: int


def check_name(db: Database, spec: TuneSpec) -> bool:
    """Whether the study `spec` names exists already; SpecError if its name is taken by a grid, by a
    study with another tune file, or by an Optuna study with trials and no experiment. Reads only."""
    with db.session() as s:
        exp = s.scalar(select(Experiment).where(Experiment.name == spec.name))
        study = None if exp is None else s.get(TuningStudy, exp.id)
        if exp is not None and study is None:
            raise SpecError(spec.path, "name", f"experiment {spec.name!r} exists and is not a study")
        if study is not None and study.spec_yaml != spec.spec_yaml:
            raise SpecError(
                spec.path,
                "name",
                f"study {spec.name!r} exists with another tune file",
                hint=f"use a new name, or `orch resume {spec.name}` to continue it",
            )
        if exp is None and _optuna_trials(s, spec.name):
            raise SpecError(
                spec.path,
                "name",
                f"this database holds an Optuna study {spec.name!r} with trials but no experiment of that "
                "name",
                hint=f"use a new name, or remove it with `optuna delete-study --study-name {spec.name} "
                "--storage ORCH_DB_URL`",
            )
    return exp is not None


def _optuna_trials(session: Any, name: str) -> int:
    """Trials of Optuna's study `name` in this database, read from its tables (0 without them): reading
    through Optuna's storage would create its tables."""
    from sqlalchemy import inspect, text

    if not inspect(session.connection()).has_table("studies"):
        return 0
    return int(
        session.execute(
            text(
                "SELECT count(*) FROM trials t JOIN studies s ON s.study_id = t.study_id "
                "WHERE s.study_name = :name"
            ),
            {"name": name},
        ).scalar_one()
    )


def record_tune(db: Database, spec: TuneSpec) -> TuneOutcome:
    """Record the tuning experiment (no runs yet: the tuner adds them) and create its study."""
    from orchestrator.experiments import record_grid

    check_name(db, spec)
    # Optuna's study first: what can fail in building it fails before any row of ours is written.
    optuna_study = open_study(spec, storage_for(db.url))
    grid = GridSpec(
        path=spec.path,
        name=spec.name,
        source=spec.source,
        spec_yaml=spec.spec_yaml,
        runs=(),
        evaluate=validation_protocol(spec),
        description=spec.description,
    )
    outcome = record_grid(db, grid, study=True)
    with unfenced(db, Unfenced.FIRST_ROWS) as s:
        exp_id = s.scalar(select(Experiment.id).where(Experiment.name == spec.name))
        assert exp_id is not None
        if s.get(TuningStudy, exp_id) is None:
            s.add(TuningStudy(experiment_id=exp_id, study_name=spec.name, spec_yaml=spec.spec_yaml))
    return TuneOutcome(spec.name, outcome.created, len(optuna_study.get_trials(deepcopy=False)))


def load_study_spec(db: Database, experiment: str) -> TuneSpec | None:
    """The tune file of a tuning experiment, None for an experiment that is not a study."""
    with db.session() as s:
        row = s.execute(
            select(TuningStudy.spec_yaml)
            .join(Experiment, Experiment.id == TuningStudy.experiment_id)
            .where(Experiment.name == experiment)
        ).first()
    return None if row is None else parse_tune(row[0], f"<study {experiment}>", limits=GridLimits.none())


def trial_value(snaps: list[SnapshotReturns], spec: TuneSpec) -> tuple[float, int] | None:
    """(objective, chosen iteration) from a run's validated snapshots; None if none has a finite value."""
    its, vals = _validated(snaps, spec)
    if not its:
        return None
    by = "best" if spec.objective.metric == "best_snapshot" else "threshold_area"
    best = choose(vals)
    if best is None:  # every validation return is nan (failed or not finite)
        return None
    return validation_score(its, vals, by, spec.objective.threshold), its[best]


def _validated(snaps: list[SnapshotReturns], spec: TuneSpec) -> tuple[list[int], list[float]]:
    """Iterations and validation returns (mean over the validation targets) of the validated snapshots."""
    its, vals = [], []
    for x in snaps:
        if all(t in x.returns for t in spec.validation):
            its.append(x.iteration)
            vals.append(sum(x.returns[t] for t in spec.validation) / len(spec.validation))
    return its, vals


class Tuner(BaseHook):
    """The scheduler hook that runs a study. See the module docstring."""

    def __init__(self, db: Database, experiment: str, spec: TuneSpec) -> None:
        self.db = db
        self.name = experiment
        self.spec = spec
        self.storage = fenced_storage_for(db.url)
        """Optuna's storage; once the scheduler starts, every write to it confirms the lease first"""
        self.study = open_study(spec, self.storage)
        self.study_id = self.storage.get_study_id_from_name(spec.name)
        with db.session() as s:
            exp_id = s.scalar(select(Experiment.id).where(Experiment.name == experiment))
            assert exp_id is not None
            self.experiment_id = int(exp_id)
        self._done = False
        self._requested_heldout = False
        self._last_sync = 0.0
        self._due = False
        """an evaluation came in or a run ended since the last sync"""
        self._run_of: dict[int, int] | None = None
        self._trial_ids: dict[int, int] = {}
        self._waiting_since: dict[object, float] = {}
        """when the tuner began waiting for a finished run's validations (by run id) or the held-out"""

    # --- the hook protocol ----------------------------------------------------------------------
    # An evaluation or a run's end only marks the study due: the scheduler calls `on_tick` once per pass
    # of its loop, after starting what its free slots allow, so the study's reads and writes (Optuna's
    # storage is several round trips) run once per pass however many results came in, and never hold
    # up a job's start.
    def on_start(self, ctl: Any) -> None:
        self.storage.guard = ctl.confirm_lease
        self._requested_heldout = False
        self._run_of = self._read_mapping()
        self.sync(ctl)

    def on_evaluation(self, ctl: Any, record: Any) -> None:
        self._due = True

    def on_run_ended(self, ctl: Any, run_id: int, status: Any) -> None:
        self._due = True

    def on_tick(self, ctl: Any) -> None:
        if self._due or time.monotonic() - self._last_sync >= SYNC_EVERY_S:
            self.sync(ctl)

    def finished(self) -> bool:
        return self._done

    # --- the work -------------------------------------------------------------------------------
    def sync(self, ctl: Any) -> None:
        """Bring the study up to date with the database, then ask for trials while there is room."""
        self._last_sync = time.monotonic()
        self._due = False
        if self._done:
            return
        trials = self.study.get_trials(deepcopy=False)
        # A new trial may reuse a finished run: advance it too. At most ASKS_PER_SYNC rounds, so that a
        # space of few configurations, whose every new trial is told at once, still hands the
        # scheduler its loop back (cancel, heartbeats) between syncs.
        for _ in range(min(self.spec.n_trials, ASKS_PER_SYNC) + 1):
            statuses, told = self._advance_all(ctl, trials)
            if told:
                trials = self.study.get_trials(deepcopy=False)
            if not self._fill(ctl, trials, statuses):
                break
            trials = self.study.get_trials(deepcopy=False)
        self._finish_if_done(ctl, trials)

    def _advance_all(self, ctl: Any, trials: list[Any]) -> tuple[dict[int, RunStatus], bool]:
        """Report, prune and tell the running trials; their runs' statuses, and whether any was told."""
        running = import_optuna().trial.TrialState.RUNNING
        mapping = self._mapping()
        for t in trials:
            if t.state == running and t.number not in mapping:  # asked, but the run was not recorded
                mapping[t.number] = self._run_for(ctl, t.number, t.params)
        live = [t for t in trials if t.state == running]
        runs = self._runs({mapping[t.number] for t in live})
        returns = self._returns(list(runs))
        told = False
        for t in live:
            told |= self._advance(ctl, t, mapping[t.number], runs, returns)
        return runs, told

    def _advance(self, ctl: Any, t: Any, run_id: int, runs: dict[int, RunStatus], returns: Any) -> bool:
        """Report the trial's new validation returns; prune or tell it if its run is done: whether told."""
        optuna = import_optuna()
        status = runs.get(run_id)
        snaps = returns.get(run_id, [])
        its, vals = _validated(snaps, self.spec)
        new = [
            (it, value)
            for it, value in zip(its, vals, strict=True)
            if it not in t.intermediate_values and math.isfinite(value)
        ]
        for it, value in new:  # what `Trial.report` writes, without building a Trial for it
            self.storage.set_trial_intermediate_value(self._trial_id(t.number), it, value)
        if status == RunStatus.FAILED:  # a cancelled run is resumed with its experiment: its trial waits
            self.study.tell(t.number, state=optuna.trial.TrialState.FAIL)
            return True
        if status == RunStatus.PRUNED or (
            new and status != RunStatus.FINISHED and self._should_prune(t.number)
        ):
            if status not in (RunStatus.FINISHED, RunStatus.PRUNED):
                ctl.request_stop(run_id, status="pruned", reason=f"trial {t.number} pruned by its validation")
            self.study.tell(t.number, state=optuna.trial.TrialState.PRUNED)
            log.info("trial %d (run %d) pruned", t.number, run_id)
            return True
        if status == RunStatus.FINISHED and snaps and (len(its) == len(snaps) or self._stalled(run_id, its)):
            result = trial_value(snaps, self.spec)
            if result is None:  # no snapshot with a finite validation return
                self.study.tell(t.number, state=optuna.trial.TrialState.FAIL)
                return True
            value, iteration = result
            self.storage.set_trial_user_attr(self._trial_id(t.number), "best_iteration", iteration)
            self.storage.set_trial_user_attr(self._trial_id(t.number), "run_id", run_id)
            self.study.tell(t.number, value)
            log.info("trial %d (run %d): %.4g at iteration %d", t.number, run_id, value, iteration)
            return True
        return False

    def _should_prune(self, number: int) -> bool:
        if self.spec.pruner == "none":  # Optuna's NopPruner: no need to read the study to say no
            return False
        trial = import_optuna().trial.Trial(self.study, self._trial_id(number))
        return bool(trial.should_prune())

    def _fill(self, ctl: Any, trials: list[Any], statuses: dict[int, RunStatus]) -> bool:
        """Ask for trials while fewer than `parallel` trials wait on training; whether any was asked.

        A trial counts while its run is pending or running, also when it shares that run with another
        trial (it sampled the same configuration): so the study never has more than `parallel` trials
        waiting on training, whatever the sampler repeats. A trial whose configuration finished
        training before ends the asking, so that `sync` tells it before asking for more.
        `trials` and `statuses` (the running trials' runs) are as `_advance_all` left them."""
        optuna = import_optuna()
        mapping = self._mapping()
        asked = [t for t in trials if t.state != optuna.trial.TrialState.WAITING]
        training = (RunStatus.PENDING, RunStatus.RUNNING)
        waiting = sum(
            1
            for t in asked
            if t.state == optuna.trial.TrialState.RUNNING and statuses.get(mapping[t.number]) in training
        )
        count = len(asked)
        while count < self.spec.n_trials and waiting < self.spec.parallel:
            trial = self.study.ask()
            count += 1
            params = suggest(trial, self.spec)
            run_id = self._run_for(ctl, trial.number, params)
            log.info("trial %d: %s", trial.number, json.dumps(params, default=str))
            if self._runs({run_id}).get(run_id) not in training:
                break  # a configuration trained before: its finished run tells the trial
            waiting += 1
        return count > len(asked)

    def _run_for(self, ctl: Any, number: int, params: Mapping[str, Any]) -> int:
        """The run of trial `number`: the run of its configuration, added if there is none yet."""
        config = self.spec.trial_config(params)
        key = run_key(config)
        with self.db.session() as s:
            run_id = s.scalar(select(Run.id).where(Run.experiment_id == self.experiment_id, Run.key == key))
        if run_id is None:
            run_id = ctl.add_runs([config])[0]
        with ctl.write() as s:
            if s.get(TuningTrial, (self.experiment_id, number)) is None:
                s.add(TuningTrial(experiment_id=self.experiment_id, trial_number=number, run_id=int(run_id)))
        self._mapping()[number] = int(run_id)
        return int(run_id)

    def _finish_if_done(self, ctl: Any, trials: list[Any]) -> None:
        optuna = import_optuna()
        mapping = self._mapping()
        trials = [t for t in trials if t.state != optuna.trial.TrialState.WAITING]
        if len(trials) < self.spec.n_trials or any(
            t.state == optuna.trial.TrialState.RUNNING for t in trials
        ):
            return
        complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
        if not complete:
            log.warning("study %s: no trial completed (all pruned or failed); nothing to choose", self.name)
            self._mark_finished(ctl, None, None)
            return
        best = max(complete, key=lambda t: (t.value, -t.number))
        best_run = mapping[best.number]
        snaps = self._returns([mapping[t.number] for t in complete], heldout=True)
        wanted: set[int] = set()
        for t in complete:
            by_it = {x.iteration: x for x in snaps.get(mapping[t.number], [])}
            chosen = by_it.get(int(t.user_attrs.get("best_iteration", -1)))
            if chosen is not None:
                wanted.add(chosen.snapshot_id)
        best_snaps = snaps.get(best_run, [])
        if best_snaps:
            wanted.add(best_snaps[-1].snapshot_id)  # its last snapshot
            with_train = [x for x in best_snaps if x.train_return is not None]
            if with_train:  # and the one best on the source env (its training return)
                wanted.add(max(with_train, key=lambda x: x.train_return or 0.0).snapshot_id)
        by_id = {x.snapshot_id: x for xs in snaps.values() for x in xs}
        missing = [
            sid for sid in sorted(wanted) if any(t not in by_id[sid].returns for t in self.spec.targets)
        ]
        if missing and not self._stalled(HELDOUT, []):
            if not self._requested_heldout:
                e = self.spec.evaluate
                ctl.request_evaluations(
                    missing,
                    list(self.spec.targets),
                    episodes=e.episodes,
                    steps_per_seed=e.steps_per_seed,
                    deterministic=e.deterministic,
                    purpose=HELDOUT,
                )
                self._requested_heldout = True
                log.info("study %s: %d chosen snapshots go to the held-out targets", self.name, len(missing))
            return
        self._mark_finished(ctl, best_run, int(best.user_attrs.get("best_iteration", -1)))

    def _mark_finished(self, ctl: Any, run_id: int | None, iteration: int | None) -> None:
        with ctl.write() as s:
            row = s.get(TuningStudy, self.experiment_id)
            assert row is not None
            row.chosen_run_id = run_id
            row.chosen_iteration = iteration
            row.finished_at = utcnow()
        self._done = True

    def _stalled(self, key: object, have: list[int]) -> bool:
        """Whether waiting on `key` has lasted STALL_S (then go on with what there is, if anything)."""
        since = self._waiting_since.setdefault(key, time.monotonic())
        if time.monotonic() - since < STALL_S or (key != HELDOUT and not have):
            return False
        log.warning(
            "study %s: %s waited %.0f s for evaluations; going on without them", self.name, key, STALL_S
        )
        return True

    # --- reading --------------------------------------------------------------------------------
    def _trial_id(self, number: int) -> int:
        if number not in self._trial_ids:
            self._trial_ids[number] = int(
                self.storage.get_trial_id_from_study_id_trial_number(self.study_id, number)
            )
        return self._trial_ids[number]

    def _mapping(self) -> dict[int, int]:
        """Trial number -> run id: read once, then kept up to date here (this tuner is its only writer)."""
        if self._run_of is None:
            self._run_of = self._read_mapping()
        return self._run_of

    def _read_mapping(self) -> dict[int, int]:
        with self.db.session() as s:
            rows = s.execute(
                select(TuningTrial.trial_number, TuningTrial.run_id).where(
                    TuningTrial.experiment_id == self.experiment_id
                )
            ).all()
        return {int(n): int(r) for n, r in rows}

    def _runs(self, run_ids: set[int]) -> dict[int, RunStatus]:
        if not run_ids:
            return {}
        with self.db.session() as s:
            rows = s.execute(select(Run.id, Run.status).where(Run.id.in_(list(run_ids)))).all()
        return {int(i): RunStatus(st) for i, st in rows}

    def _returns(self, run_ids: list[int], heldout: bool = False) -> Any:
        """Snapshots of the runs with their validation returns (the experiment's own protocol), or
        with their held-out returns (the evaluations this tuner requested)."""
        with self.db.session() as s:
            if heldout:
                return run_snapshot_returns(s, run_ids, self.spec.targets, purpose=HELDOUT)
            return run_snapshot_returns(s, run_ids, self.spec.validation, purpose=PROTOCOL)


def tuner_for(db: Database, experiment: str) -> Tuner | None:
    """The hook a tuning experiment's scheduler runs; None for an experiment that is not a study."""
    spec = load_study_spec(db, experiment)
    return None if spec is None else Tuner(db, experiment, spec)
