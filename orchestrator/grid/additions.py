"""Adding to a recorded experiment while it runs or not: runs, evaluation requests, stop requests.

These are the tuner's and `orch select`'s way in (a running scheduler picks each change up within a
heartbeat): `add_runs`, `request_evaluations`, `request_stop`, each one transaction; the `insert_*` /
`mark_stop` forms take a session, for the scheduler's recorder.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from db.models import (
    PROTOCOL,
    EvaluationRequest,
    Experiment,
    ExperimentStatus,
    Role,
    Run,
    RunStatus,
    Snapshot,
    TargetEnv,
)
from db.queries import get_experiment
from db.session import Database
from db.writes import Unfenced, unfenced
from orchestrator.errors import BadInputError
from orchestrator.grid.init_from import ResolvedInit
from orchestrator.grid.spec import (
    TRAIN_KEYS,
    Budget,
    RunSpec,
    cross_key_problems,
    recorded_config,
    run_key,
)
from workers import strict_yaml

PURPOSE_RE = re.compile(r"[a-z][a-z0-9_-]{0,31}")
MAX_REQUEST_EPISODES = 10_000
MAX_REQUEST_STEPS = 1_000_000


def resolve_run(config: Mapping[str, Any], source: str) -> RunSpec:
    """A run from training keys (the others at their defaults), resolved as the grid resolves its runs."""
    unknown = sorted(set(config) - set(TRAIN_KEYS) - {"source"})
    if unknown:
        nearest = strict_yaml.nearest(unknown[0], TRAIN_KEYS)
        raise BadInputError(
            f"unknown training key {unknown[0]!r}" + (f"; did you mean {nearest}?" if nearest else ""),
            hint=f"known keys: {', '.join(sorted(TRAIN_KEYS))}",
        )
    if config.get("source", source) != source:
        raise BadInputError(f"source {config['source']!r} is not the experiment's ({source!r})")
    resolved: dict[str, Any] = {k: spec.default for k, spec in TRAIN_KEYS.items()}
    for key, value in config.items():
        if key != "source":
            try:
                resolved[key] = TRAIN_KEYS[key].check(value)
            except ValueError as exc:
                raise BadInputError(f"{key}: {exc}") from None
    resolved["source"] = source
    if "batch_size" in config and resolved.get("minibatch_size") is not None:
        raise BadInputError(
            "minibatch_size is given with batch_size: give one (batch_size is per env, minibatch_size in all)"
        )
    resolved = recorded_config(resolved)
    for key, problem in cross_key_problems(resolved):
        raise BadInputError(f"{key} {problem}")
    return RunSpec(key=run_key(resolved), config=resolved)


def add_pending_runs(
    s: Session, exp: Experiment, runs: Sequence[RunSpec], inits: Mapping[str, ResolvedInit] | None = None
) -> list[Run]:
    """Insert runs known not to be in `exp` yet, pending: the one way runs enter an experiment.

    `inits`: the starting snapshot of each fine-tuned run, by run key (`orchestrator.grid.init_from`).
    """
    inits = inits or {}
    rows = [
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
            init_snapshot_id=init.snapshot_id if (init := inits.get(r.key)) else None,
            init_uri=init.uri if init else None,
            init_origin=init.origin if init else None,
        )
        for r in runs
    ]
    s.add_all(rows)
    return rows


def insert_runs(s: Session, exp: Experiment, runs: Sequence[RunSpec]) -> list[int]:
    """The ids of `runs` in `exp`, in order, adding those not there yet."""
    ids = dict(s.execute(select(Run.key, Run.id).where(Run.experiment_id == exp.id)).all())
    new = [r for r in {r.key: r for r in runs}.values() if r.key not in ids]
    rows = add_pending_runs(s, exp, new)
    s.flush()
    ids.update({row.key: row.id for row in rows})
    if new and exp.status in (ExperimentStatus.FINISHED, ExperimentStatus.FAILED):
        exp.status = ExperimentStatus.PENDING
    return [ids[r.key] for r in runs]


def add_runs(db: Database, experiment_name: str, configs: Sequence[Mapping[str, Any]]) -> list[int]:
    """Add runs to an existing experiment as its grid would: their ids, in the order of `configs`.

    A config is training keys (the others at their defaults); a run's key is the hash of its resolved
    config, so a config already there gives the existing run. A running scheduler picks new runs up
    within a heartbeat; otherwise `orch resume` trains them.
    """
    with unfenced(db, Unfenced.REQUEST) as s:
        exp = get_experiment(s, experiment_name)
        return insert_runs(s, exp, [resolve_run(c, exp.source) for c in configs])


def insert_evaluation_requests(
    s: Session,
    exp: Experiment,
    snapshot_ids: Sequence[int],
    target_names: Sequence[str],
    budget: Budget,
) -> list[int]:
    """Record requests for the (snapshot, target) pairs not requested with this budget yet: their ids."""
    from workers.envs import EnvParamError, parse_target

    if budget.purpose == PROTOCOL or not PURPOSE_RE.fullmatch(budget.purpose):
        raise BadInputError(
            f"purpose {budget.purpose!r} must be a short lower-case word other than {PROTOCOL!r}",
            hint="e.g. 'validation'",
        )
    if (
        not 1 <= budget.episodes <= MAX_REQUEST_EPISODES
        or not 1 <= budget.steps_per_seed <= MAX_REQUEST_STEPS
    ):
        raise BadInputError(
            f"episodes must be 1..{MAX_REQUEST_EPISODES} and steps_per_seed 1..{MAX_REQUEST_STEPS} "
            f"(got {budget.episodes}, {budget.steps_per_seed})"
        )
    wanted = list(dict.fromkeys(int(i) for i in snapshot_ids))
    found = set(
        s.scalars(
            select(Snapshot.id)
            .join(Run, Run.id == Snapshot.run_id)
            .where(Run.experiment_id == exp.id, Snapshot.role == Role.PROTAGONIST, Snapshot.id.in_(wanted))
        )
    )
    missing = [i for i in wanted if i not in found]
    if missing:
        raise BadInputError(
            f"snapshot {missing[0]} is not a protagonist snapshot of experiment {exp.name!r}",
            hint=f"`orch sql \"SELECT snapshot_id FROM buffer_results WHERE experiment='{exp.name}'\"`",
        )
    targets: list[TargetEnv] = []
    for name in dict.fromkeys(target_names):
        try:
            spec = parse_target(name)
        except EnvParamError as exc:
            raise BadInputError(str(exc)) from None
        target = s.scalar(select(TargetEnv).where(TargetEnv.name == spec.name))
        if target is None:  # known from now on, but not one of the experiment's own targets
            target = TargetEnv(name=spec.name, base=spec.base, params_json=json.dumps(dict(spec.params)))
            s.add(target)
            s.flush()
        targets.append(target)
    existing = set(
        s.execute(
            select(EvaluationRequest.snapshot_id, EvaluationRequest.target_env_id).where(
                EvaluationRequest.experiment_id == exp.id,
                EvaluationRequest.purpose == budget.purpose,
                EvaluationRequest.episodes == budget.episodes,
                EvaluationRequest.steps_per_seed == budget.steps_per_seed,
                EvaluationRequest.deterministic == budget.deterministic,
            )
        )
    )
    rows = [
        EvaluationRequest(
            experiment_id=exp.id,
            snapshot_id=sid,
            target_env_id=t.id,
            episodes=budget.episodes,
            steps_per_seed=budget.steps_per_seed,
            deterministic=budget.deterministic,
            purpose=budget.purpose,
        )
        for sid in wanted
        for t in targets
        if (sid, t.id) not in existing
    ]
    s.add_all(rows)
    s.flush()
    return [r.id for r in rows]


def request_evaluations(
    db: Database,
    experiment_name: str,
    snapshot_ids: Sequence[int],
    target_names: Sequence[str],
    *,
    episodes: int,
    steps_per_seed: int,
    deterministic: bool = True,
    purpose: str = "validation",
) -> int:
    """Ask for snapshots of the experiment to be evaluated on targets with their own budget.

    The experiment's scheduler evaluates them like its own; results go to `evaluations`/`episodes`
    with this purpose and budget (the view `validation_results`), beside and apart from the
    experiment's own protocol (`buffer_results`). A target the experiment does not have is added to
    target_envs only. Pairs already requested with this budget are not asked again; returns how many
    (snapshot, target) requests are new.
    """
    budget = Budget(int(episodes), int(steps_per_seed), bool(deterministic), purpose)
    return request_budget(db, experiment_name, snapshot_ids, target_names, budget)


def request_budget(
    db: Database,
    experiment_name: str,
    snapshot_ids: Sequence[int],
    target_names: Sequence[str],
    budget: Budget,
) -> int:
    """`request_evaluations` with its budget as one value: how many (snapshot, target) requests are new."""
    with unfenced(db, Unfenced.REQUEST) as s:
        exp = get_experiment(s, experiment_name)
        return len(insert_evaluation_requests(s, exp, snapshot_ids, target_names, budget))


STOP_STATUSES = (RunStatus.PRUNED, RunStatus.CANCELLED, RunStatus.FAILED)


def mark_stop(s: Session, run_id: int, status: str, reason: str | None) -> bool:
    """Ask the scheduler to stop a run; False if the run has ended already."""
    try:
        stop = RunStatus(status)
    except ValueError:
        stop = None
    if stop not in STOP_STATUSES:
        raise BadInputError(
            f"a run is stopped as {', '.join(st.value for st in STOP_STATUSES)}, not {status!r}"
        )
    run = s.get(Run, run_id)
    if run is None:
        raise BadInputError(f"no run with id {run_id}", hint="`orch status EXP` lists the runs")
    if run.status not in (RunStatus.PENDING, RunStatus.RUNNING):
        return False
    run.stop_status = stop
    run.stop_reason = None if reason is None else str(reason)[:2000]
    return True


def request_stop(db: Database, run_id: int, status: str = "pruned", reason: str | None = None) -> bool:
    """Stop a run: its scheduler kills its job at its next tick and marks it `status` (pruned by
    default) with `reason` as its error. False if the run had ended already."""
    with unfenced(db, Unfenced.REQUEST) as s:
        return mark_stop(s, run_id, status, reason)
