"""The evaluations `orch select` needs, and having the experiment's scheduler do them.

Validation evaluations carry the purpose "validation" and their own budget (`--episodes`); held-out
targets the experiment does not evaluate itself get the purpose "heldout" with the experiment's full
protocol. Both are evaluation requests (`request_evaluations`): a live scheduler picks them up, else one
runs attached, as `orch resume --wait` would (so it also continues the experiment's unfinished work).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy import delete, select

from db.models import PROTOCOL, Evaluation, EvaluationStatus, Run, Snapshot, TargetEnv
from db.queries import get_experiment
from db.selection import SelectionBuffer, selection_buffer
from db.session import Database
from orchestrator.errors import OrchError
from orchestrator.experiments import Budget, request_evaluations
from orchestrator.settings import Settings
from orchestrator.spec import EvaluateSpec

VALIDATION = "validation"
HELDOUT = "heldout"
POLL_S = 1.0


@dataclass(frozen=True)
class Budgets:
    validation: Budget
    heldout: Budget

    @classmethod
    def of(cls, protocol: EvaluateSpec, episodes: int) -> Budgets:
        return cls(
            validation=Budget(episodes, protocol.steps_per_seed, protocol.deterministic, VALIDATION),
            heldout=Budget(protocol.episodes, protocol.steps_per_seed, protocol.deterministic, HELDOUT),
        )


def buffers(
    database: Database, experiment: str, validation: Sequence[str], targets: Sequence[str], budgets: Budgets
) -> tuple[SelectionBuffer, SelectionBuffer]:
    """(held-out and source returns at the full protocol, validation returns at the validation budget)."""
    with database.session() as s:
        source = selection_buffer(s, experiment, ()).source
        full = selection_buffer(
            s, experiment, (*targets, source), purposes=(PROTOCOL, HELDOUT), budget=budgets.heldout.key
        )
        val = selection_buffer(
            s, experiment, validation, purposes=(VALIDATION,), budget=budgets.validation.key
        )
    return full, val


@dataclass(frozen=True)
class LeftOut:
    """A snapshot `orch select` could not score on a target, and why."""

    snapshot_id: int
    run_id: int
    iteration: int
    target: str
    reason: str

    def to_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


def left_out(
    database: Database, experiment: str, validation: Sequence[str], targets: Sequence[str], budgets: Budgets
) -> list[LeftOut]:
    """The snapshots whose select evaluation (validation at its budget, held-out at the protocol's) is
    not ok: failed (the object could not be loaded) or not finite, with the evaluation's reason."""
    wanted = [(budgets.validation, tuple(validation)), (budgets.heldout, tuple(targets))]
    with database.session() as s:
        exp = get_experiment(s, experiment)
        rows = s.execute(
            select(
                Evaluation.snapshot_id,
                Snapshot.run_id,
                Snapshot.iteration,
                TargetEnv.name,
                Evaluation.purpose,
                Evaluation.budget,
                Evaluation.error,
            )
            .join(Snapshot, Snapshot.id == Evaluation.snapshot_id)
            .join(Run, Run.id == Snapshot.run_id)
            .join(TargetEnv, TargetEnv.id == Evaluation.target_env_id)
            .where(Run.experiment_id == exp.id, Evaluation.status != EvaluationStatus.OK)
            .order_by(Snapshot.run_id, Snapshot.iteration, TargetEnv.name)
        ).all()
    out = []
    for sid, run_id, iteration, target, purpose, budget, error in rows:
        for b, names in wanted:
            if target in names and (purpose, budget) in ((b.purpose, b.key), (PROTOCOL, "")):
                out.append(LeftOut(int(sid), int(run_id), int(iteration), str(target), str(error or "")))
                break
    return out


def retry_recovered(
    database: Database, store_url: str, experiment: str, candidates: Sequence[LeftOut]
) -> int:
    """Forget the failed select evaluations whose snapshot's object verifies now (it was repaired), so
    that they are asked again; how many were forgotten."""
    from db.store import SnapshotStore

    store = SnapshotStore(store_url)
    with database.session() as s:
        exp = get_experiment(s, experiment)
        rows = s.execute(
            select(Evaluation.id, Snapshot.uri)
            .join(Snapshot, Snapshot.id == Evaluation.snapshot_id)
            .join(Run, Run.id == Snapshot.run_id)
            .where(
                Run.experiment_id == exp.id,
                Evaluation.status == EvaluationStatus.FAILED,
                Evaluation.purpose.in_((VALIDATION, HELDOUT)),
                Evaluation.snapshot_id.in_([c.snapshot_id for c in candidates]),
            )
        ).all()
    sound = [int(eid) for eid, uri in rows if store.verify(uri) is None]
    if sound:
        with database.session() as s:
            s.execute(delete(Evaluation).where(Evaluation.id.in_(sound)))
    return len(sound)


def missing(buffer: SelectionBuffer, targets: Sequence[str]) -> dict[str, list[int]]:
    """target -> ids of the snapshots with no return on it in `buffer`."""
    return {t: [x.snapshot_id for x in buffer.snapshots if t not in x.returns] for t in targets}


def ensure_evaluations(
    database: Database,
    settings: Settings,
    experiment: str,
    validation: Sequence[str],
    targets: Sequence[str],
    budgets: Budgets,
    *,
    quiet: bool = False,
    train_cpus: int = 1,
    backend: object | None = None,
) -> int:
    """Have every snapshot evaluated on `validation` and `targets`; how many evaluations were asked for.

    A failed evaluation whose snapshot's object verifies again (it was repaired) is asked again."""
    retry_recovered(
        database, settings.store_url, experiment, left_out(database, experiment, validation, targets, budgets)
    )
    full, val = buffers(database, experiment, validation, targets, budgets)
    asked = 0
    for budget, lacking in (
        (budgets.validation, missing(val, validation)),
        (budgets.heldout, missing(full, targets)),
    ):
        for target, ids in lacking.items():
            if ids:
                asked += request_evaluations(
                    database,
                    experiment,
                    ids,
                    [target],
                    episodes=budget.episodes,
                    steps_per_seed=budget.steps_per_seed,
                    deterministic=budget.deterministic,
                    purpose=budget.purpose,
                )
    if not _complete(database, experiment, validation, targets, budgets):
        if scheduler_alive(database, experiment):
            while not _complete(database, experiment, validation, targets, budgets):
                if not scheduler_alive(database, experiment):
                    break
                time.sleep(POLL_S)
        else:
            _run_attached(database, settings, experiment, quiet=quiet, train_cpus=train_cpus, backend=backend)
    full, val = buffers(database, experiment, validation, targets, budgets)
    left = sum(len(ids) for ids in missing(val, validation).values()) + sum(
        len(ids) for ids in missing(full, targets).values()
    )
    if left:
        raise OrchError(
            f"{left} evaluations of experiment {experiment!r} are not done (failed or interrupted)",
            hint="`orch select` again asks for them once more; the scheduler's log says what failed",
        )
    return asked


def _complete(
    database: Database, experiment: str, validation: Sequence[str], targets: Sequence[str], budgets: Budgets
) -> bool:
    full, val = buffers(database, experiment, validation, targets, budgets)
    return not any(missing(val, validation).values()) and not any(missing(full, targets).values())


def scheduler_alive(database: Database, experiment: str) -> bool:
    """Whether a live scheduler holds the experiment's lease."""
    from db.lease import holder
    from db.queries import get_experiment

    with database.session() as s:
        current = holder(s, get_experiment(s, experiment).id)
    return current is not None and current.alive()


def _run_attached(
    database: Database, settings: Settings, experiment: str, *, quiet: bool, train_cpus: int, backend: object
) -> None:
    from orchestrator.commands.common import err_console, out_console
    from orchestrator.progress import RichDisplay
    from orchestrator.scheduler import Scheduler, hooks_for

    with RichDisplay(err_console() if quiet else out_console()) as display:
        Scheduler(
            database,
            settings,
            experiment,
            display=display,
            train_cpus=train_cpus,
            hooks=hooks_for(database, experiment),
            backend=backend,  # type: ignore[arg-type]
        ).run()
