"""Rows from what the workers send back: an evaluation's row with its status, finite metric values, the
snapshot a run resumes from, and the evaluations of finished batches written in one go. Functions over a
session, used by the recorder."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence, Set
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

from sqlalchemy import insert, select
from sqlalchemy.orm import Session

from db.models import PROTOCOL, Episode, Evaluation, EvaluationStatus, Role, Snapshot
from orchestrator.grid.spec import Budget
from orchestrator.scheduler.hooks import EvaluationRecord, IterationRecord
from orchestrator.scheduler.outcomes import RecordedEvaluations

if TYPE_CHECKING:  # annotations only
    from workers.jobs import IterationResult, SnapshotEvaluation

EvaluationKey = tuple[int, int, str, str]
"""an evaluation's natural key: (snapshot_id, target_env_id, purpose, budget key)"""


@dataclass(frozen=True)
class FinishedBatch:
    """An evaluation job's results: one target env, one budget."""

    target_env_id: int
    target: str
    budget: Budget
    results: Sequence[SnapshotEvaluation]
    request_ids: Mapping[int, int | None]
    """per snapshot id: the evaluation request it answers (None for the experiment's protocol)"""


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


def evaluation_values(res: SnapshotEvaluation, target_env_id: int) -> dict[str, Any]:
    """The `evaluations` columns of a worker's result, as a bulk insert takes them: NaN and inf become
    NULL, and the status says why."""
    mean, std, length = finite(res.mean_return), finite(res.std_return), finite(res.mean_length)
    values: dict[str, Any] = {
        "snapshot_id": res.snapshot_id,
        "target_env_id": target_env_id,
        "episodes": len(res.episodes),
        "mean_return": mean,
        "std_return": std,
        "mean_length": length,
        "status": EvaluationStatus.OK,
        "error": None,
        "node": res.node,
    }
    if res.error is not None:
        values["status"], values["error"] = EvaluationStatus.FAILED, res.error[:2000]
    elif mean is None or std is None:
        returns = [e.return_ for e in res.episodes]
        bad = [r for r in returns if finite(r) is None]
        nan = sum(1 for r in bad if r != r)
        values["status"] = EvaluationStatus.NON_FINITE
        values["error"] = (
            f"{len(bad)} of {len(returns)} episode returns are not finite "
            f"({nan} NaN, {len(bad) - nan} infinite)"
            if bad
            else f"the mean or std of the returns overflows (mean {res.mean_return}, std {res.std_return})"
        )
    return values


def write_evaluations(
    s: Session, experiment: str, batches: Sequence[FinishedBatch], reported: Set[EvaluationKey]
) -> tuple[RecordedEvaluations, set[EvaluationKey]]:
    """Insert the batches' new evaluations and their episodes, in three statements whatever their
    number (a query, two inserts); what was recorded, and the keys it reports (for the caller to add
    to `reported` once committed).

    Idempotent by the evaluations' natural key, checked in the same transaction: a key already in the
    table is not written again, so a call repeated after a commit whose acknowledgement was lost writes
    nothing twice. Such an evaluation is still reported (once: unless its key is in `reported`, what
    this process has reported so far), so the repeated call reports what the lost commit wrote. Results
    for snapshots that are gone meanwhile (their run is trained again) are dropped.
    """
    ids = sorted({res.snapshot_id for b in batches for res in b.results})
    if not ids:
        return RecordedEvaluations(0, 0, ()), set()
    target_ids = sorted({b.target_env_id for b in batches})
    # the snapshots and their evaluations on these targets, in one query (one round trip to a server)
    known = s.execute(
        select(
            Snapshot.id,
            Snapshot.run_id,
            Snapshot.iteration,
            Snapshot.timesteps,
            Evaluation.target_env_id,
            Evaluation.purpose,
            Evaluation.budget,
            Evaluation.id,
            Evaluation.mean_return,
            Evaluation.request_id,
            Evaluation.status,
            Evaluation.error,
        )
        .outerjoin(
            Evaluation,
            (Evaluation.snapshot_id == Snapshot.id) & Evaluation.target_env_id.in_(target_ids),
        )
        .where(Snapshot.id.in_(ids))
    ).all()
    snapshots = {int(row[0]): (int(row[1]), int(row[2]), int(row[3])) for row in known}
    existing = {
        (int(sid), int(tid), purpose, budget): (int(eid), mean, request_id, status, error)
        for sid, _, _, _, tid, purpose, budget, eid, mean, request_id, status, error in known
        if eid is not None
    }
    seen: set[EvaluationKey] = set()
    recorded: list[tuple[FinishedBatch, int, int, float | None, int | None]] = []
    """(batch, snapshot id, evaluation id, mean return, request id) of each evaluation reported"""
    new_rows: list[dict[str, Any]] = []
    new_of: list[tuple[FinishedBatch, SnapshotEvaluation]] = []
    failed = failed_requested = 0
    faults: list[str] = []
    for b in batches:
        for res in b.results:
            key = (res.snapshot_id, b.target_env_id, b.budget.purpose, b.budget.key)
            if res.snapshot_id not in snapshots or key in seen:
                continue
            seen.add(key)
            if key in existing:  # written before: by a commit this process did not hear of, or reported
                if key in reported:
                    continue
                eid, mean, request_id, status, error = existing[key]
                if status == EvaluationStatus.FAILED:
                    if b.budget.purpose == PROTOCOL:
                        failed += 1
                    else:
                        failed_requested += 1
                if status != EvaluationStatus.OK:
                    faults.append(f"on {b.target}: snapshot {res.snapshot_id}: {error}")
                recorded.append((b, res.snapshot_id, eid, mean, request_id))
                continue
            values = evaluation_values(res, b.target_env_id)
            values["purpose"], values["budget"] = b.budget.purpose, b.budget.key
            values["request_id"] = b.request_ids.get(res.snapshot_id)
            if values["status"] == EvaluationStatus.FAILED:
                run_id = snapshots[res.snapshot_id][0]
                values["error"] = (
                    f"{values['error']}; `orch resume {experiment} --run {run_id}` trains its run again"
                )[:2000]
                if b.budget.purpose == PROTOCOL:
                    failed += 1
                else:
                    failed_requested += 1
            if values["status"] != EvaluationStatus.OK:
                faults.append(f"on {b.target}: snapshot {res.snapshot_id}: {values['error']}")
            new_rows.append(values)
            new_of.append((b, res))
    if new_rows:
        new_ids = s.scalars(
            insert(Evaluation).returning(Evaluation.id, sort_by_parameter_order=True), new_rows
        ).all()
        episodes: list[EpisodeRow] = []
        for eid, values, (b, res) in zip(new_ids, new_rows, new_of, strict=True):
            recorded.append((b, res.snapshot_id, int(eid), values["mean_return"], values["request_id"]))
            episodes.extend(
                EpisodeRow(int(eid), e.seed, e.episode, finite(e.return_), int(e.length), bool(e.complete))
                for e in res.episodes
            )
        if episodes:
            insert_episodes(s, episodes)
    records = tuple(
        EvaluationRecord(
            evaluation_id=eid,
            snapshot_id=sid,
            run_id=snapshots[sid][0],
            iteration=snapshots[sid][1],
            target=b.target,
            purpose=b.budget.purpose,
            episodes=b.budget.episodes,
            steps_per_seed=b.budget.steps_per_seed,
            deterministic=b.budget.deterministic,
            mean_return=mean,
            request_id=request_id,
            timesteps=snapshots[sid][2],
        )
        for b, sid, eid, mean, request_id in recorded
    )
    keys = {(sid, b.target_env_id, b.budget.purpose, b.budget.key) for b, sid, *_ in recorded}
    return RecordedEvaluations(len(records), failed, tuple(faults), records, failed_requested), keys


def iteration_records(run_id: int, results: Sequence[IterationResult]) -> tuple[IterationRecord, ...]:
    """A training result's iterations as the recorder commits them: each metric finite or None."""
    return tuple(
        IterationRecord(
            run_id=run_id,
            iteration=r.iteration,
            phase=r.phase,
            timesteps=r.timesteps,
            metrics={k: finite(v) for k, v in r.metrics.items() if k != "phase"},
        )
        for r in results
    )


class EpisodeRow(NamedTuple):
    """One row of `episodes`, in `EPISODE_COLUMNS`' order (the driver takes it as it is)."""

    evaluation_id: int
    seed: int
    episode: int
    return_: float | None
    """None where the return was not finite"""
    length: int
    complete: bool


EPISODE_COLUMNS = ("evaluation_id", "seed", "episode", "return", "length", "complete")


def insert_episodes(s: Session, rows: Sequence[EpisodeRow]) -> None:
    """Insert episode rows through the driver: 32 rows an evaluation, where SQLAlchemy's per-row
    parameter processing costs more than the insert itself. SQLite takes them as one executemany;
    PostgreSQL as one INSERT from six arrays (`unnest`), a statement of fixed text whatever the number
    of rows (one round trip, parsed once)."""
    conn = s.connection()
    quote = conn.dialect.identifier_preparer.quote
    columns = ", ".join(quote(Episode.__table__.c[name].name) for name in EPISODE_COLUMNS)
    head = f"INSERT INTO {Episode.__tablename__} ({columns}) "
    if conn.dialect.name == "postgresql":
        arrays = "%s::integer[], %s::integer[], %s::integer[], %s::float8[], %s::integer[], %s::boolean[]"
        conn.exec_driver_sql(
            f"{head}SELECT * FROM unnest({arrays})", tuple(list(c) for c in zip(*rows, strict=True))
        )
        return
    mark = "?" if conn.dialect.paramstyle == "qmark" else "%s"
    conn.exec_driver_sql(head + "VALUES (" + ", ".join([mark] * len(EPISODE_COLUMNS)) + ")", list(rows))


def finite(value: object) -> float | None:
    """`value` as a float, or None where it is none, not a number, NaN or infinite."""
    if value is None:
        return None
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return x if x - x == 0.0 else None  # NaN and ±inf give NaN
