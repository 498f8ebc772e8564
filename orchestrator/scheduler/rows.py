"""Rows from what the workers send back: an evaluation's row with its status, finite metric values, the
snapshot a run resumes from. Pure functions over a session, used by the recorder."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from sqlalchemy import select
from sqlalchemy.orm import Session

from db.models import Evaluation, EvaluationStatus, Role, Snapshot

if TYPE_CHECKING:  # annotations only: the workers' modules import torch
    from workers.evaluate import SnapshotEvaluation


def newest_verified_snapshot(
    s: Session, run_id: int, verify: Callable[[str], str | None]
) -> tuple[Snapshot | None, list[str]]:
    """The run's newest protagonist snapshot whose object verifies, and why each newer one does not."""
    skipped: list[str] = []
    for snap in s.scalars(
        select(Snapshot)
        .where(Snapshot.run_id == run_id, Snapshot.role == Role.PROTAGONIST)
        .order_by(Snapshot.iteration.desc())
    ):
        why = verify(snap.uri)
        if why is None:
            return snap, skipped
        skipped.append(f"iteration {snap.iteration}, sha256 {snap.sha256[:12]}: {why}")
    return None, skipped


def evaluation_row(res: SnapshotEvaluation, target_env_id: int) -> Evaluation:
    """The `evaluations` row of a worker's result: NaN and inf become NULL, and the status says why."""
    mean, std, length = finite(res.mean_return), finite(res.std_return), finite(res.mean_length)
    ev = Evaluation(
        snapshot_id=res.snapshot_id,
        target_env_id=target_env_id,
        episodes=len(res.episodes),
        mean_return=mean,
        std_return=std,
        mean_length=length,
        status=EvaluationStatus.OK,
        node=res.node,
    )
    if res.error is not None:
        ev.status, ev.error = EvaluationStatus.FAILED, res.error[:2000]
    elif mean is None or std is None:
        returns = [e.return_ for e in res.episodes]
        bad = [r for r in returns if finite(r) is None]
        nan = sum(1 for r in bad if r != r)
        ev.status = EvaluationStatus.NON_FINITE
        ev.error = (
            f"{len(bad)} of {len(returns)} episode returns are not finite "
            f"({nan} NaN, {len(bad) - nan} infinite)"
            if bad
            else f"the mean or std of the returns overflows (mean {res.mean_return}, std {res.std_return})"
        )
    return ev


def finite(value: object) -> float | None:
    if value is None:
        return None
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return x if x == x and x not in (float("inf"), float("-inf")) else None
