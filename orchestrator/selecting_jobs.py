"""The evaluations `orch select` needs: what is missing, and having the scheduler do it."""

from __future__ import annotations

from collections.abc import Sequence

from db.selection import selection_buffer
from db.session import Database
from orchestrator.errors import OrchError
from orchestrator.settings import Settings
from orchestrator.spec import EvaluateSpec


def missing(
    database: Database, experiment: str, targets: Sequence[str], *, purpose: str | None = None
) -> dict[str, list[int]]:
    """target name -> ids of the protagonist snapshots with no evaluation on it (for `purpose`)."""
    with database.session() as s:
        buffer = selection_buffer(s, experiment, targets, purpose=purpose)
    return {t: [x.snapshot_id for x in buffer.snapshots if t not in x.returns] for t in targets}


def ensure_evaluations(
    database: Database,
    settings: Settings,
    experiment: str,
    validation: Sequence[str],
    targets: Sequence[str],
    *,
    episodes: int,
    protocol: EvaluateSpec,
    quiet: bool = False,
) -> None:
    """Make sure every snapshot is evaluated on `validation` (a budget of `episodes`) and on `targets`
    (the experiment's full protocol)."""
    lacking = {
        **{
            ("validation", t): ids
            for t, ids in missing(database, experiment, validation, purpose="validation").items()
        },
        **{("target", t): ids for t, ids in missing(database, experiment, targets).items()},
    }
    n = sum(len(ids) for ids in lacking.values())
    if n:
        raise OrchError(f"{n} evaluations missing for experiment {experiment!r}")
