"""`orch report`: an experiment's results as one self-contained HTML page."""

from __future__ import annotations

from pathlib import Path

import typer

from orchestrator.commands.common import DbOption, out_console, settings_from, shows_errors
from orchestrator.errors import BadInputError


@shows_errors
def report_command(
    experiment: str = typer.Argument(..., help="The experiment to report on."),
    output: Path | None = typer.Option(
        None, "-o", "--output", help="HTML file to write (default: EXPERIMENT-report.html)."
    ),
    threshold: float | None = typer.Option(
        None,
        "--threshold",
        help="Return threshold for threshold areas (default: the grid's evaluate.threshold).",
    ),
    reps: int = typer.Option(10_000, "--bootstrap-reps", min=100, help="Bootstrap resamples per interval."),
    db: str | None = DbOption,
) -> None:
    """Plots and tables of an experiment's results (Plotly, works offline)."""
    from db.results import experiment_results
    from db.session import Database
    from orchestrator.report import build_report

    settings = settings_from(db)
    database = Database(settings.db_url)
    try:
        with database.session() as s:
            results = experiment_results(s, experiment)
    finally:
        database.dispose()
    page = build_report(results, threshold=threshold, reps=reps)
    path = output or Path(f"{experiment}-report.html")
    try:
        path.write_text(page, encoding="utf-8")
    except OSError as exc:
        raise BadInputError(f"cannot write {path}: {exc.strerror or exc}") from None
    out_console().print(f"report on [bold]{experiment}[/] written to {path} ({len(page) / 1e6:.1f} MB)")
