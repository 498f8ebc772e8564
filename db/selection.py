"""Read models for choosing snapshots: every protagonist snapshot of an experiment with its returns."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from db.models import PROTOCOL, Evaluation, Role, Run, Snapshot, TargetEnv
from db.queries import get_experiment


@dataclass(frozen=True)
class SelectionRun:
    id: int
    seed: int
    status: str
    config: dict[str, object]


@dataclass(frozen=True)
class SnapshotReturns:
    """One protagonist snapshot and its mean return on each target it was evaluated on."""

    snapshot_id: int
    run_id: int
    iteration: int
    train_return: float | None
    returns: dict[str, float]
    """target name -> mean return (nan for an evaluation without one: failed, or not finite)"""
    episodes: dict[str, int]
    """target name -> episodes behind that mean"""


@dataclass(frozen=True)
class SelectionBuffer:
    experiment: str
    source: str
    evaluate_json: str
    runs: tuple[SelectionRun, ...]
    snapshots: tuple[SnapshotReturns, ...]
    """ordered by run, then iteration"""


def known_targets(session: Session) -> tuple[str, ...]:
    return tuple(session.scalars(select(TargetEnv.name).order_by(TargetEnv.name)))


def run_snapshot_returns(
    session: Session, run_ids: Sequence[int], targets: Sequence[str], *, purpose: str = PROTOCOL
) -> dict[int, list[SnapshotReturns]]:
    """run id -> its protagonist snapshots (by iteration) with their returns on `targets` (evaluations
    made for `purpose`: the experiment's own protocol by default)."""
    if not run_ids:
        return {}
    snaps = session.execute(
        select(Snapshot.id, Snapshot.run_id, Snapshot.iteration, Snapshot.train_return)
        .where(Snapshot.run_id.in_(list(run_ids)), Snapshot.role == Role.PROTAGONIST)
        .order_by(Snapshot.run_id, Snapshot.iteration)
    ).all()
    returns: dict[int, dict[str, float]] = {int(sid): {} for sid, *_ in snaps}
    episodes: dict[int, dict[str, int]] = {int(sid): {} for sid, *_ in snaps}
    if targets and snaps:
        for sid, target, mean, n in session.execute(
            select(Evaluation.snapshot_id, TargetEnv.name, Evaluation.mean_return, Evaluation.episodes)
            .join(TargetEnv, TargetEnv.id == Evaluation.target_env_id)
            .join(Snapshot, Snapshot.id == Evaluation.snapshot_id)
            .where(
                Snapshot.run_id.in_(list(run_ids)),
                TargetEnv.name.in_(list(targets)),
                Evaluation.purpose == purpose,
            )
        ):
            returns[int(sid)][str(target)] = math.nan if mean is None else float(mean)
            episodes[int(sid)][str(target)] = int(n)
    out: dict[int, list[SnapshotReturns]] = {int(r): [] for r in run_ids}
    for sid, run_id, iteration, train_return in snaps:
        out[int(run_id)].append(
            SnapshotReturns(
                snapshot_id=int(sid),
                run_id=int(run_id),
                iteration=int(iteration),
                train_return=None if train_return is None else float(train_return),
                returns=returns[int(sid)],
                episodes=episodes[int(sid)],
            )
        )
    return out


def selection_buffer(
    session: Session,
    name: str,
    targets: Sequence[str],
    *,
    purposes: Sequence[str] = (PROTOCOL,),
    budget: str | None = None,
) -> SelectionBuffer:
    """Experiment `name`'s snapshots with their returns on `targets` (a target not evaluated is absent).

    Only evaluations made for one of `purposes` count, the first that has one winning; those that are
    not the experiment's own protocol must have been made with `budget` (evaluations.budget) when it is
    given. Raises NotFoundError for an unknown experiment.
    """
    exp = get_experiment(session, name)
    runs = tuple(
        SelectionRun(id=r.id, seed=r.seed, status=r.status.value, config=json.loads(r.config_json))
        for r in session.scalars(select(Run).where(Run.experiment_id == exp.id).order_by(Run.id))
    )
    snaps = session.execute(
        select(Snapshot.id, Snapshot.run_id, Snapshot.iteration, Snapshot.train_return)
        .join(Run, Run.id == Snapshot.run_id)
        .where(Run.experiment_id == exp.id, Snapshot.role == Role.PROTAGONIST)
        .order_by(Snapshot.run_id, Snapshot.iteration)
    ).all()
    returns: dict[int, dict[str, float]] = {int(sid): {} for sid, *_ in snaps}
    episodes: dict[int, dict[str, int]] = {int(sid): {} for sid, *_ in snaps}
    rank: dict[tuple[int, str], int] = {}
    if targets:
        stmt = (
            select(
                Evaluation.snapshot_id,
                TargetEnv.name,
                Evaluation.mean_return,
                Evaluation.episodes,
                Evaluation.purpose,
                Evaluation.budget,
            )
            .join(TargetEnv, TargetEnv.id == Evaluation.target_env_id)
            .join(Snapshot, Snapshot.id == Evaluation.snapshot_id)
            .join(Run, Run.id == Snapshot.run_id)
            .where(
                Run.experiment_id == exp.id,
                TargetEnv.name.in_(list(targets)),
                Evaluation.purpose.in_(list(purposes)),
            )
        )
        order = {p: i for i, p in enumerate(purposes)}
        for sid, target, mean, n, purpose, made_with in session.execute(stmt):
            if purpose != PROTOCOL and budget is not None and made_with != budget:
                continue
            key = (int(sid), str(target))
            if int(sid) in returns and order[purpose] < rank.get(key, len(order)):
                rank[key] = order[purpose]
                returns[int(sid)][str(target)] = math.nan if mean is None else float(mean)
                episodes[int(sid)][str(target)] = int(n)
    return SelectionBuffer(
        experiment=exp.name,
        source=exp.source,
        evaluate_json=exp.evaluate_json,
        runs=runs,
        snapshots=tuple(
            SnapshotReturns(
                snapshot_id=int(sid),
                run_id=int(run_id),
                iteration=int(iteration),
                train_return=None if train_return is None else float(train_return),
                returns=returns[int(sid)],
                episodes=episodes[int(sid)],
            )
            for sid, run_id, iteration, train_return in snaps
        ),
    )
