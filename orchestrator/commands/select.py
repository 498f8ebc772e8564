"""`orch select EXP --validation TARGETS --targets TARGETS`: choose snapshots on a validation task."""

from __future__ import annotations

import math

import typer
from rich.console import Console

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
from orchestrator.commands.tables import print_table, print_text
from orchestrator.select.numbers import RULE_TITLES, SelectionReport, selection_rows


def parse_targets(values: list[str], option: str) -> tuple[str, ...]:
    """Canonical target names from repeated and/or comma-separated option values."""
    from orchestrator.select.jobs import parse_targets as parse

    return parse(values, option)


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
    from orchestrator.select.jobs import check_selection, run_selection

    validation_names, target_names = check_selection(validation, targets, by)
    settings = settings_from(db, store)
    database = existing_database(settings)
    outcome = run_selection(
        database,
        settings,
        experiment,
        validation_names,
        target_names,
        episodes=episodes,
        by=by,
        display_console=err_console() if json_output else out_console(),
        warn=lambda text: err_console().print(f"[yellow]warning:[/] {text}", markup=True, highlight=False),
    )
    if json_output:
        print_json(outcome.to_dict())
        return
    print_selection(out_console(), outcome.report)
    for x in outcome.left_out:
        err_console().print(
            f"left out: snapshot {x.snapshot_id} (run {x.run_id}, iteration {x.iteration}) on {x.target}: "
            f"{x.reason}",
            markup=False,
            highlight=False,
        )


def print_selection(console: Console, report: SelectionReport) -> None:
    """The picks as a table that fits the terminal (plain aligned text when piped), then what it means."""
    print_table(
        console,
        ["configuration", "target", *RULE_TITLES.values(), "ρ"],
        selection_rows(report),
        title=f"{report.experiment}: snapshots chosen on {', '.join(report.validation)}",
    )
    print_text(
        console,
        "each rule's pick as iteration: return on the held-out target (regret: the oracle's return minus "
        f"the pick's); source-best by {report.source_from.replace('_', ' ')}; the oracle needs the target; "
        "ρ: rank correlation of validation and target return over the configuration's snapshots",
    )
    for target, c in report.correlation.items():
        rho = "–" if not math.isfinite(c.rho) else f"{c.rho:+.2f}"
        print_text(console, f"rank correlation of validation and {target} return over {c.n} snapshots: {rho}")
    if report.chosen_configuration is not None:
        print_text(
            console, f"configuration chosen on validation ({report.by}): {report.chosen_configuration}"
        )
