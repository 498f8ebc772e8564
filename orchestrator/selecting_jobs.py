"""The evaluations `orch select` needs, and having the experiment's scheduler do them.

Validation evaluations carry the purpose "validation" and their own budget (`--episodes`); held-out
targets the experiment does not evaluate itself get the purpose "heldout" with the experiment's full
protocol. Both are evaluation requests (`request_evaluations`): a live scheduler picks them up, else one
runs attached, as `orch resume --wait` would (so it also continues the experiment's unfinished work).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

from db.models import PROTOCOL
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
    """Have every snapshot evaluated on `validation` and `targets`; how many evaluations were asked for."""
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
