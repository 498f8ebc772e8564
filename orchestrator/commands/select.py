"""`orch select EXP --validation TARGETS --targets TARGETS`: choose snapshots on a validation task."""

from __future__ import annotations

import math

import typer
from rich.table import Table

from orchestrator.commands.common import (
    DbOption,
    StoreOption,
    err_console,
    existing_database,
    out_console,
    print_json,
    settings_from,
    shows_errors,
)
from orchestrator.errors import BadInputError

RULE_TITLES = {
    "validation": "validation-best",
    "last": "last",
    "source": "source-best",
    "oracle": "oracle (needs the target)",
}


def parse_targets(values: list[str], option: str) -> tuple[str, ...]:
    """Canonical target names from repeated and/or comma-separated option values."""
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


@shows_errors
def select_command(
    experiment: str = typer.Argument(..., help="The experiment whose snapshots to choose from."),
    validation: list[str] = typer.Option(
        ..., "--validation", help="Validation target(s), comma-separated or repeated: the surrogate task."
    ),
    targets: list[str] = typer.Option(
        ..., "--targets", help="Held-out target(s), comma-separated or repeated."
    ),
    episodes: int = typer.Option(4, "--episodes", min=1, help="Validation episodes per snapshot and target."),
    by: str = typer.Option(
        "best", "--by", help="Choose the configuration by its best validation snapshot or threshold_area."
    ),
    json_output: bool = typer.Option(False, "--json", help="Print JSON for scripts."),
    db: str | None = DbOption,
    store: str | None = StoreOption,
) -> None:
    """Evaluate every snapshot on the validation targets with a few episodes, pick, and compare on the
    held-out targets: the pick's return, the last and the source-best snapshot's, the oracle's, regrets."""
    from db.queries import experiment_summaries
    from db.selection import selection_buffer
    from orchestrator.selecting import build_selection
    from orchestrator.selection import BY
    from orchestrator.spec import EvaluateSpec

    if by not in BY:
        raise BadInputError(f"--by must be one of {', '.join(BY)} (got {by!r})")
    validation_names = parse_targets(validation, "--validation")
    target_names = parse_targets(targets, "--targets")
    for v in validation_names:
        if v in target_names:
            raise BadInputError(
                f"--validation {v} is also a held-out target", hint="validation and held-out targets differ"
            )
    settings = settings_from(db, store)
    database = existing_database(settings)
    with database.session() as s:
        names = [x.name for x in experiment_summaries(s)]
    if experiment not in names:
        raise BadInputError(
            f"no experiment named {experiment!r}",
            hint=f"known experiments: {', '.join(names) or 'none'} (`orch status`)",
        )
    with database.session() as s:
        buffer = selection_buffer(s, experiment, ())
    protocol = EvaluateSpec.from_json(buffer.evaluate_json)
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
    if partial:
        err_console().print(f"[yellow]warning:[/] {partial}", markup=True, highlight=False)
    threshold = protocol.threshold
    if by == "threshold_area" and threshold is None:
        raise BadInputError(
            f"--by threshold_area: experiment {experiment!r} has no threshold",
            hint="add evaluate.threshold to its grid and submit it again, or use --by best",
        )

    from orchestrator.selecting_jobs import Budgets, buffers, ensure_evaluations, left_out

    budgets = Budgets.of(protocol, episodes)
    ensure_evaluations(
        database, settings, experiment, validation_names, target_names, budgets, quiet=json_output
    )
    full, val = buffers(database, experiment, validation_names, target_names, budgets)
    report = build_selection(full, val, validation_names, target_names, by=by, threshold=threshold)
    excluded = left_out(database, experiment, validation_names, target_names, budgets)
    if json_output:
        print_json({**report.to_dict(), "left_out": [x.to_dict() for x in excluded], "partial": partial})
        return
    _print(report)
    for x in excluded:
        err_console().print(
            f"left out: snapshot {x.snapshot_id} (run {x.run_id}, iteration {x.iteration}) on {x.target}: "
            f"{x.reason}",
            markup=False,
            highlight=False,
        )


def _fmt(x: float) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.0f}"


def _print(report) -> None:  # type: ignore[no-untyped-def]
    console = out_console()
    table = Table(
        title=f"{report.experiment}: snapshots chosen on {', '.join(report.validation)}",
        caption="return on the held-out target (regret: the oracle's return minus the pick's); "
        f"source-best by {report.source_from.replace('_', ' ')}",
    )
    table.add_column("configuration", overflow="fold")
    table.add_column("target", overflow="fold")
    for title in RULE_TITLES.values():
        table.add_column(f"{title}\niteration: return (regret)", overflow="fold")
    table.add_column("ρ validation/target")
    for row in report.configurations:
        cells = []
        for rule in RULE_TITLES:
            p = row.picks.picks.get(rule)
            if p is None:
                cells.append("–")
            elif rule == "oracle":
                cells.append(f"{p.iteration}: {_fmt(p.target_return)}")
            else:
                cells.append(f"{p.iteration}: {_fmt(p.target_return)} ({_fmt(p.regret)})")
        rho = row.picks.validation_vs_target.rho
        table.add_row(row.label, row.target, *cells, "–" if not math.isfinite(rho) else f"{rho:+.2f}")
    console.print(table)
    for target, c in report.correlation.items():
        rho = "–" if not math.isfinite(c.rho) else f"{c.rho:+.2f}"
        console.print(f"rank correlation of validation and {target} return over {c.n} snapshots: {rho}")
    if report.chosen_configuration is not None:
        console.print(
            f"configuration chosen on validation ({report.by}): [bold]{report.chosen_configuration}[/]"
        )
