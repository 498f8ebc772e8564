"""`orch report`: experiments' results as one self-contained HTML page."""

from __future__ import annotations

from pathlib import Path

import typer

from orchestrator.commands.common import (
    DbOption,
    StoreOption,
    existing_database,
    naming_experiment,
    out_console,
    settings_from,
    shows_errors,
)
from orchestrator.errors import BadInputError
from orchestrator.files import write_whole

X_HELP = (
    "x-axis of learning curves and buffer plots: iteration, steps (env steps) or time (training wall time)."
)


def _iterations(text: str | None) -> tuple[int, ...]:
    if not text:
        return ()
    try:
        return tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise BadInputError(
            f"--iterations takes whole numbers separated by commas, got {text!r}",
            hint="e.g. --iterations 150,170",
        ) from None


@shows_errors
def report_command(
    experiments: list[str] = typer.Argument(
        ..., help="The experiment(s) to report on; several share one page, labelled by experiment."
    ),
    output: Path | None = typer.Option(
        None, "-o", "--output", help="HTML file to write (default: EXPERIMENT-report.html)."
    ),
    threshold: float | None = typer.Option(
        None,
        "--threshold",
        help="Return threshold for threshold areas (default: the grid's evaluate.threshold).",
    ),
    reps: int = typer.Option(10_000, "--bootstrap-reps", min=100, help="Bootstrap resamples per interval."),
    x: str = typer.Option("iteration", "--x", help=X_HELP),
    config: str | None = typer.Option(
        None, "--config", help="Chosen-iterations table (Table 5.3): the configuration, by its label."
    ),
    iterations: str | None = typer.Option(
        None, "--iterations", help="Chosen-iterations table: snapshot iterations, e.g. 150,170."
    ),
    validation: str | None = typer.Option(
        None,
        "--validation",
        help="Chosen-iterations table: add the best iteration on this target (default: the source env).",
    ),
    best_on: str | None = typer.Option(
        None, "--best-on", help="Best-iterations table (Table 5.5) on this target."
    ),
    top: int = typer.Option(3, "--top", min=1, help="Best-iterations table: iterations per configuration."),
    videos: bool = typer.Option(
        False, "--videos", help="Embed a short clip of the best snapshot on each target (slow)."
    ),
    db: str | None = DbOption,
    store: str | None = StoreOption,
) -> None:
    """Plots and tables of experiments' results (Plotly, works offline)."""
    from db.results import experiment_results
    from orchestrator.report import X_AXES, TableOptions, build_report, combine

    if x not in X_AXES:
        raise BadInputError(f"unknown --x {x!r}", hint=f"use one of: {', '.join(X_AXES)}")
    options = TableOptions(
        config=config, iterations=_iterations(iterations), validation=validation, best_on=best_on, top=top
    )
    settings = settings_from(db, store)
    database = existing_database(settings)
    sections, extras = None, None
    try:
        loaded = []
        for name in experiments:
            with naming_experiment(database, settings, name), database.session() as s:
                loaded.append(experiment_results(s, name))
        results = combine(loaded)
        from orchestrator.select.section import with_selection
        from orchestrator.tune.report import with_tuning

        sections, extras = with_tuning(database, experiments, sections, extras)
        sections, extras = with_selection(database, experiments, sections, extras)
    finally:
        database.dispose()
    if videos:
        from orchestrator.report import DEFAULT_SECTIONS, add_section
        from orchestrator.report.videos import VIDEO_SECTION, best_snapshot_videos

        sections = add_section(sections or DEFAULT_SECTIONS, VIDEO_SECTION, before="transfer")
        extras = {**(extras or {}), "videos": best_snapshot_videos(results, settings.store_url)}
    from orchestrator.report import DEFAULT_SECTIONS as DEFAULT_REPORT_SECTIONS

    page = build_report(
        results,
        threshold=threshold,
        reps=reps,
        x=x,
        table_options=options,
        extras=extras,
        sections=DEFAULT_REPORT_SECTIONS if sections is None else sections,
    )
    path = output or Path(f"{'+'.join(experiments)}-report.html")
    write_whole(path, page.encode("utf-8"))
    out_console().print(f"report on [bold]{results.name}[/] written to {path} ({len(page) / 1e6:.1f} MB)")
