"""The evaluations `orch select` needs, and having the experiment's scheduler do them.

Validation evaluations carry the purpose "validation" and their own budget (`--episodes`); held-out
targets the experiment does not evaluate itself get the purpose "heldout" with the experiment's full
protocol. Both are evaluation requests (`request_evaluations`): a live scheduler picks them up, else one
runs attached, as `orch resume --wait` would (so it also continues the experiment's unfinished work).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from sqlalchemy import delete, select

from db.models import HELDOUT, PROTOCOL, VALIDATION, Evaluation, EvaluationStatus, Run, Snapshot, TargetEnv
from db.queries import get_experiment
from db.selection import SelectionBuffer, selection_buffer
from db.session import Database
from db.writes import Unfenced, unfenced
from orchestrator.errors import BadInputError, OrchError
from orchestrator.grid.additions import request_budget
from orchestrator.grid.spec import Budget, EvaluateSpec
from orchestrator.select.numbers import SelectionReport
from orchestrator.settings import Settings

POLL_S = 1.0


@dataclass(frozen=True)
class Budgets:
    """The two budgets of `orch select`'s evaluations, both the experiment's protocol but for purpose
    (and the validation episodes)."""

    validation: Budget
    """on the validation targets: `episodes` episodes per snapshot"""
    heldout: Budget
    """on the held-out targets the experiment does not evaluate itself: the full protocol"""

    @classmethod
    def of(cls, protocol: Budget, episodes: int) -> Budgets:
        return cls(
            validation=dataclasses.replace(protocol, episodes=episodes, purpose=VALIDATION),
            heldout=dataclasses.replace(protocol, purpose=HELDOUT),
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
    with database.session() as s:  # a read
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
        with unfenced(database, Unfenced.REQUEST) as s:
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
    console: object | None = None,
) -> int:
    """Have every snapshot evaluated on `validation` and `targets`; how many evaluations were asked for.

    A scheduler run here shows its progress on `console` (default: stdout, stderr when `quiet`). A
    failed evaluation whose snapshot's object verifies again (it was repaired) is asked again."""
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
                asked += request_budget(database, experiment, ids, [target], budget)
    if not _complete(database, experiment, validation, targets, budgets):
        if scheduler_alive(database, experiment):
            while not _complete(database, experiment, validation, targets, budgets):
                if not scheduler_alive(database, experiment):
                    break
                time.sleep(POLL_S)
        else:
            _run_attached(
                database,
                settings,
                experiment,
                quiet=quiet,
                train_cpus=train_cpus,
                backend=backend,
                console=console,
            )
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
    database: Database,
    settings: Settings,
    experiment: str,
    *,
    quiet: bool,
    train_cpus: int,
    backend: object,
    console: object | None = None,
) -> None:
    from rich.console import Console

    from orchestrator.attached import run_attached
    from orchestrator.progress import display_for

    if not isinstance(console, Console):
        console = Console(file=sys.stderr if quiet else sys.stdout, highlight=False, soft_wrap=True)
    with display_for(console) as display:
        run_attached(database, settings, experiment, display=display, train_cpus=train_cpus, backend=backend)


# --- `orch select` as a whole -------------------------------------------------------------------


def parse_targets(values: Sequence[str], option: str) -> tuple[str, ...]:
    """Canonical target names from repeated and/or comma-separated values (BadInputError naming
    `option` for one that does not parse)."""
    from workers.envs import EnvParamError, parse_target

    names: list[str] = []
    for value in values:
        for part in value.split(","):
            part = part.strip()
            if not part:
                continue
            try:
                names.append(parse_target(part).name)
            except EnvParamError as exc:
                raise BadInputError(f"{option}: {exc}", hint=_target_hint()) from None
    if not names:
        raise BadInputError(f"{option}: give at least one target env", hint=_target_hint())
    return tuple(dict.fromkeys(names))


def _target_hint() -> str:
    from workers.envs import describe

    bases = ", ".join(e.name for e in describe())
    return f"targets are {bases} with parameters, e.g. hopper?torso_mass=6 (see `orch envs`)"


@dataclass(frozen=True)
class SelectionOutcome:
    """What `orch select` found: the picks, the snapshots it could not score, and a warning when the
    experiment is still training."""

    report: SelectionReport
    left_out: list[LeftOut]
    partial: str | None

    def to_dict(self) -> dict[str, object]:
        """The document `orch select --json` prints."""
        return {
            **self.report.to_dict(),
            "left_out": [x.to_dict() for x in self.left_out],
            "partial": self.partial,
        }


def check_selection(
    validation: Sequence[str],
    targets: Sequence[str],
    by: str,
    option_names: tuple[str, str] = ("--validation", "--targets"),
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The canonical validation and held-out target names; BadInputError for a bad rule, a target
    that does not parse, or a validation target that is also held out."""
    from orchestrator.select.rules import BY

    if by not in BY:
        raise BadInputError(f"--by must be one of {', '.join(BY)} (got {by!r})")
    validation_names = parse_targets(validation, option_names[0])
    target_names = parse_targets(targets, option_names[1])
    for v in validation_names:
        if v in target_names:
            raise BadInputError(
                f"{option_names[0]} {v} is also a held-out target",
                hint="validation and held-out targets differ",
            )
    return validation_names, target_names


def run_selection(
    database: Database,
    settings: Settings,
    experiment: str,
    validation: Sequence[str],
    targets: Sequence[str],
    *,
    episodes: int = 4,
    by: str = "best",
    display_console: object | None = None,
    warn: Callable[[str], None] | None = None,
    backend: object | None = None,
) -> SelectionOutcome:
    """Everything `orch select` does after reading its arguments: every snapshot evaluated on the
    validation targets with `episodes` episodes and on the held-out targets with the experiment's
    protocol (by its scheduler, here if none runs), then the picks. `warn` is told, before the
    evaluations, when the experiment is still training."""
    from db.queries import experiment_summaries
    from orchestrator.select.numbers import build_selection

    with database.session() as s:
        names = [x.name for x in experiment_summaries(s)]
    if experiment not in names:
        raise BadInputError(
            f"no experiment named {experiment!r}",
            hint=f"known experiments: {', '.join(names) or 'none'} (`orch status`)",
        )
    with database.session() as s:
        buffer = selection_buffer(s, experiment, ())
    evaluate = EvaluateSpec.from_json(buffer.evaluate_json)
    if not buffer.snapshots:
        raise BadInputError(
            f"experiment {experiment!r} has no snapshots to choose from yet",
            hint=f"`orch status {experiment}` shows its training",
        )
    unfinished = [r for r in buffer.runs if r.status in ("pending", "running")]
    partial = (
        f"experiment {experiment!r} is still training ({len(unfinished)} of {len(buffer.runs)} runs "
        "unfinished): this chooses among the snapshots so far, and each run's 'last' is its newest yet"
        if unfinished
        else None
    )
    if partial and warn is not None:
        warn(partial)
    threshold = evaluate.threshold
    if by == "threshold_area" and threshold is None:
        raise BadInputError(
            f"--by threshold_area: experiment {experiment!r} has no threshold",
            hint="add evaluate.threshold to its grid and submit it again, or use --by best",
        )
    budgets = Budgets.of(evaluate.protocol, episodes)
    ensure_evaluations(
        database, settings, experiment, validation, targets, budgets, console=display_console, backend=backend
    )
    full, val = buffers(database, experiment, validation, targets, budgets)
    report = build_selection(full, val, validation, targets, by=by, threshold=threshold)
    return SelectionOutcome(report, left_out(database, experiment, validation, targets, budgets), partial)
