"""The grid's `init_from:`: a run that starts from another experiment's snapshot (fine-tuning).

    init_from:
      experiment: thesis-humanoid-friction      # the experiment holding the snapshot
      run: {clip: 0.1}                          # a run id, a run key, or training keys to match
      role: protagonist                         # whose snapshot (the only one that starts a run)
      iteration: last                           # an iteration, last, or {best_on: TARGET}
      fresh_optimizer: true                     # Adam from scratch (false: the snapshot's moments)

`parse_init_from` checks the mapping's form (no database); `resolve_inits` turns each run's reference
into a concrete snapshot at submit time and checks that it fits the run (spaces and network shapes).
A `run:` match must pick one run, or one run per seed: then each new run starts from the source
run with its own seed. Every problem is a SpecError naming the key.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

from sqlalchemy import select
from sqlalchemy.orm import Session

from db.models import PROTOCOL, Evaluation, Experiment, Role, Run, Snapshot, TargetEnv
from orchestrator.errors import SpecError
from orchestrator.grid.labels import configuration_labels
from orchestrator.grid.reading import refuse_unknown
from workers import strict_yaml
from workers.config import grid_keys, with_added_defaults

INIT_KEYS = ("experiment", "run", "role", "iteration", "fresh_optimizer")
RUN_KEY_LENGTH = 16


@dataclass(frozen=True)
class InitRef:
    """A checked `init_from:` mapping, and where in the grid file it is written."""

    where: str
    """the grid key it is written under: init_from or variants[i].init_from"""
    experiment: str
    run: int | str | tuple[tuple[str, Any], ...] | None
    """a run id, a run key, training keys to match (sorted pairs), or None: the only run"""
    iteration: int | str
    """an iteration, "last", or the target of best_on (canonical name) prefixed "best_on:" """
    role: str = Role.PROTAGONIST.value
    fresh_optimizer: bool = True

    @property
    def best_on(self) -> str | None:
        if isinstance(self.iteration, str) and self.iteration.startswith("best_on:"):
            return self.iteration[len("best_on:") :]
        return None

    def as_config(self) -> dict[str, Any]:
        """What the run's config holds (part of its key: another reference is another run)."""
        run = dict(self.run) if isinstance(self.run, tuple) else self.run
        iteration: Any = {"best_on": self.best_on} if self.best_on is not None else self.iteration
        return {
            "experiment": self.experiment,
            "run": run,
            "role": self.role,
            "iteration": iteration,
            "fresh_optimizer": self.fresh_optimizer,
        }


def parse_init_from(raw: Any, path: str, where: str) -> InitRef | None:
    """The reference written at `where` (None for `init_from: null`: from scratch)."""
    from workers.envs import EnvParamError, parse_target

    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise SpecError(
            path, where, "must be a mapping with experiment, run, iteration (and role, fresh_optimizer)"
        )
    refuse_unknown(raw, INIT_KEYS, path, f"{where}.")
    experiment = raw.get("experiment")
    if not isinstance(experiment, str) or not experiment:
        raise SpecError(
            path, f"{where}.experiment", f"must name an experiment (got {strict_yaml.quoted(experiment)})"
        )

    run = raw.get("run")
    run_ref: int | str | tuple[tuple[str, Any], ...] | None
    if run is None:
        run_ref = None
    elif isinstance(run, bool):
        raise SpecError(
            path, f"{where}.run", f"must be a run id, a run key or a mapping (got {strict_yaml.quoted(run)})"
        )
    elif isinstance(run, int):
        run_ref = run
    elif isinstance(run, str):
        if len(run) != RUN_KEY_LENGTH or any(c not in "0123456789abcdef" for c in run):
            raise SpecError(
                path,
                f"{where}.run",
                f"{strict_yaml.quoted(run)} is not a run key (16 hex digits)",
                hint="`orch status EXP` lists them",
            )
        run_ref = run
    elif isinstance(run, dict):
        keys = grid_keys()
        pairs: dict[str, Any] = {}
        for k, v in run.items():
            if k == "source":
                pairs[k] = v
                continue
            if k not in keys:
                raise SpecError(
                    path, f"{where}.run.{strict_yaml.shorten(str(k), 60)}", "not a training key",
                    hint=f"match on training keys: {', '.join(keys)}",
                )  # fmt: skip
            try:
                pairs[k] = keys[k].check(v)
            except ValueError as exc:
                raise SpecError(path, f"{where}.run.{k}", str(exc)) from None
        run_ref = tuple(sorted(pairs.items()))
    else:
        raise SpecError(
            path, f"{where}.run", f"must be a run id, a run key or a mapping (got {strict_yaml.quoted(run)})"
        )

    role = raw.get("role", Role.PROTAGONIST.value)
    if role != Role.PROTAGONIST.value:
        raise SpecError(
            path,
            f"{where}.role",
            f"a run starts from a protagonist snapshot (got {strict_yaml.quoted(role)})",
            hint="an adversary snapshot holds no critic and acts on other dimensions",
        )

    iteration = raw.get("iteration", "last")
    it_ref: int | str
    if isinstance(iteration, dict):
        if set(iteration) != {"best_on"}:
            raise SpecError(path, f"{where}.iteration", "a mapping here is {best_on: TARGET}")
        target = iteration["best_on"]
        if not isinstance(target, str):
            raise SpecError(
                path,
                f"{where}.iteration.best_on",
                f"must be a target name (got {strict_yaml.quoted(target)})",
            )
        try:
            it_ref = "best_on:" + parse_target(target).name
        except EnvParamError as exc:
            raise SpecError(path, f"{where}.iteration.best_on", str(exc)) from None
    elif iteration == "last":
        it_ref = "last"
    elif isinstance(iteration, int) and not isinstance(iteration, bool) and iteration >= 1:
        it_ref = iteration
    else:
        raise SpecError(
            path,
            f"{where}.iteration",
            "must be a snapshot iteration (>= 1), last, or {best_on: TARGET} "
            f"(got {strict_yaml.quoted(iteration)})",
        )

    fresh = raw.get("fresh_optimizer", True)
    if not isinstance(fresh, bool):
        raise SpecError(
            path, f"{where}.fresh_optimizer", f"must be true or false (got {strict_yaml.quoted(fresh)})"
        )
    return InitRef(where, experiment, run_ref, it_ref, role, fresh)


# --------------------------------------------------------------------------------------- resolving


@dataclass(frozen=True)
class ResolvedInit:
    """A run's starting snapshot: the row, its object, and where it comes from in words."""

    snapshot_id: int
    uri: str
    origin: str


@dataclass(frozen=True)
class _SourceRun:
    id: int
    key: str
    seed: int
    config: dict[str, Any]


def _match_text(ref: InitRef) -> str:
    if ref.run is None:
        return "its only run"
    if isinstance(ref.run, int):
        return f"run {ref.run}"
    if isinstance(ref.run, str):
        return f"run key {ref.run}"
    return "{" + ", ".join(f"{k}: {v}" for k, v in ref.run) + "}"


def _pick_run(ref: InitRef, runs: Sequence[_SourceRun], seed: int, path: str) -> _SourceRun:
    where, hint = f"{ref.where}.run", f"`orch status {ref.experiment}` lists its runs"
    if ref.run is None and len(runs) > 1:
        raise SpecError(
            path,
            where,
            f"missing: experiment {ref.experiment!r} has {len(runs)} runs, not one",
            hint="say which with run: (an id, a key, or training keys such as {seed: 0})",
        )
    if isinstance(ref.run, int):
        found = [r for r in runs if r.id == ref.run]
    elif isinstance(ref.run, str):
        found = [r for r in runs if r.key == ref.run]
    else:
        pairs = ref.run or ()
        found = [r for r in runs if all(with_added_defaults(r.config).get(k) == v for k, v in pairs)]
    if not found:
        raise SpecError(
            path, where, f"experiment {ref.experiment!r} has no run matching {_match_text(ref)}", hint=hint
        )
    if len(found) == 1:
        return found[0]
    seeds = [r.seed for r in found]
    if len(set(seeds)) == len(seeds):  # one run per seed: each new run takes its own seed's
        same = [r for r in found if r.seed == seed]
        if same:
            return same[0]
        raise SpecError(
            path,
            where,
            f"{_match_text(ref)} matches one run of {ref.experiment!r} per seed "
            f"({', '.join(map(str, sorted(seeds)))}) but none with this grid's seed {seed}",
            hint="match one run (add seed: to the match), or train only the seeds the source has",
        )
    labels = configuration_labels([r.config for r in found])
    shown = "; ".join(f"run {r.id} ({label} seed={r.seed})" for r, label in zip(found, labels, strict=True))
    raise SpecError(
        path,
        where,
        f"{_match_text(ref)} matches {len(found)} runs of {ref.experiment!r}: "
        f"{strict_yaml.shorten(shown, 200)}",
        hint="add the training keys that tell them apart, or give the run id",
    )


def _pick_snapshot(s: Session, ref: InitRef, run: _SourceRun, path: str) -> tuple[Snapshot, str]:
    snaps = list(
        s.scalars(
            select(Snapshot)
            .where(Snapshot.run_id == run.id, Snapshot.role == Role(ref.role))
            .order_by(Snapshot.iteration)
        )
    )
    where = f"{ref.where}.iteration"
    if not snaps:
        raise SpecError(
            path, where, f"run {run.id} of {ref.experiment!r} has no {ref.role} snapshot yet",
            hint=f"`orch status {ref.experiment}` shows its progress",
        )  # fmt: skip
    iterations = [snap.iteration for snap in snaps]
    if ref.iteration == "last":
        return snaps[-1], f"iteration {snaps[-1].iteration} (its last)"
    if isinstance(ref.iteration, int):
        for snap in snaps:
            if snap.iteration == ref.iteration:
                return snap, f"iteration {snap.iteration}"
        shown = ", ".join(map(str, iterations[:12])) + (", ..." if len(iterations) > 12 else "")
        raise SpecError(
            path, where, f"run {run.id} of {ref.experiment!r} has no snapshot at iteration {ref.iteration}",
            hint=f"its snapshots are at iterations {shown}",
        )  # fmt: skip
    target = ref.best_on
    assert target is not None
    rows = s.execute(
        select(Snapshot.id, Evaluation.mean_return)
        .join(Evaluation, Evaluation.snapshot_id == Snapshot.id)
        .join(TargetEnv, TargetEnv.id == Evaluation.target_env_id)
        .where(
            Snapshot.run_id == run.id,
            Snapshot.role == Role(ref.role),
            TargetEnv.name == target,
            Evaluation.purpose == PROTOCOL,
        )
    ).all()
    if not rows:
        evaluated = sorted(
            set(
                s.scalars(
                    select(TargetEnv.name)
                    .join(Evaluation, Evaluation.target_env_id == TargetEnv.id)
                    .join(Snapshot, Snapshot.id == Evaluation.snapshot_id)
                    .where(Snapshot.run_id == run.id, Evaluation.purpose == PROTOCOL)
                )
            )
        )
        raise SpecError(
            path,
            f"{where}.best_on",
            f"run {run.id} of {ref.experiment!r} was never evaluated on {target}",
            hint=f"it was evaluated on: {', '.join(evaluated)}" if evaluated else "it has no evaluations yet",
        )
    finite = [(m, sid) for sid, m in rows if m is not None and math.isfinite(m)]
    if not finite:
        raise SpecError(
            path, f"{where}.best_on", f"run {run.id}'s evaluations on {target} have no finite return"
        )
    by_id = {snap.id: snap for snap in snaps}
    best_mean = max(m for m, _ in finite)
    best = min((by_id[sid] for m, sid in finite if m == best_mean), key=lambda snap: snap.iteration)
    return best, f"iteration {best.iteration} (best on {target}: {best_mean:.1f})"


class _Fit:
    """Checks snapshots against the envs of the new runs, reading each object and env once."""

    def __init__(self, store_url: str) -> None:
        from db.store import SnapshotStore

        self.store = SnapshotStore(store_url)
        self._objects: dict[str, tuple[dict[str, Any], dict[str, str]] | str] = {}
        self._dims: dict[str, tuple[int, int]] = {}

    def dims(self, source: str) -> tuple[int, int]:
        """(observations, actions) of `source`: the protagonist's, also in an RARL run."""
        if source not in self._dims:
            from workers.envs import make

            env = make(source)
            try:
                obs_shape = cast(tuple[int, ...], env.observation_space.shape)  # Boxes, both
                act_shape = cast(tuple[int, ...], env.action_space.shape)
                self._dims[source] = (int(obs_shape[0]), int(act_shape[0]))
            finally:
                env.close()
        return self._dims[source]

    def problem(self, uri: str, source: str, fresh_optimizer: bool) -> str | None:
        from db.objectfs import StoreError
        from workers.finetune import init_problem

        if uri not in self._objects:
            try:
                self._objects[uri] = self.store.get_tensors(uri)
            except StoreError as exc:
                self._objects[uri] = f"its object cannot be read ({strict_yaml.shorten(str(exc), 160)})"
        got = self._objects[uri]
        if isinstance(got, str):
            return got
        obs_dim, act_dim = self.dims(source)
        problem = init_problem(got[0], got[1], obs_dim, act_dim, fresh_optimizer=fresh_optimizer)
        return None if problem is None else f"it does not fit {source}: {problem}"


def resolve_inits(s: Session, runs: Sequence[Any], store_url: str, path: str) -> dict[str, ResolvedInit]:
    """Each fine-tuned run's starting snapshot, by run key (`runs`: RunSpecs; those without
    `init_from` are skipped). Reads only; a bad reference is a SpecError naming its key."""
    out: dict[str, ResolvedInit] = {}
    fit: _Fit | None = None
    sources: dict[str, list[_SourceRun]] = {}
    for spec in runs:
        ref: InitRef | None = spec.init_from
        if ref is None:
            continue
        if ref.experiment not in sources:
            exp = s.scalar(select(Experiment).where(Experiment.name == ref.experiment))
            if exp is None:
                raise SpecError(
                    path, f"{ref.where}.experiment", f"no experiment {ref.experiment!r} in this database",
                    hint="`orch status` lists the experiments (or pass --db)",
                )  # fmt: skip
            rows = s.execute(
                select(Run.id, Run.key, Run.seed, Run.config_json)
                .where(Run.experiment_id == exp.id)
                .order_by(Run.id)
            ).all()
            sources[ref.experiment] = [_SourceRun(i, k, seed, json.loads(c)) for i, k, seed, c in rows]
        source_runs = sources[ref.experiment]
        run = _pick_run(ref, source_runs, spec.seed, path)
        label = configuration_labels([r.config for r in source_runs])[source_runs.index(run)]
        snap, which = _pick_snapshot(s, ref, run, path)
        if fit is None:
            fit = _Fit(store_url)
        problem = fit.problem(snap.uri, str(spec.config["source"]), ref.fresh_optimizer)
        if problem is not None:
            raise SpecError(
                path,
                ref.where,
                f"snapshot {snap.id} (run {run.id} of {ref.experiment!r}, {which}): {problem}",
            )
        origin = (
            f"{ref.experiment} run {run.id} ({label} seed={run.seed}) {ref.role} {which}"
            f"{'' if ref.fresh_optimizer else ', its Adam state'}"
        )
        out[spec.key] = ResolvedInit(snap.id, snap.uri, origin)
    return out
