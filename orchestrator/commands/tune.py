"""`orch tune TUNE.yaml [--wait]`: an Optuna study whose trials are runs, chosen on a validation task."""

from __future__ import annotations

from pathlib import Path

import typer

from orchestrator.commands.common import (
    DbOption,
    StoreOption,
    out_console,
    print_json,
    settings_from,
    shows_errors,
)


@shows_errors
def tune_command(
    tune_file: Path = typer.Argument(..., help="Tune file (YAML).", show_default=False),
    wait: bool = typer.Option(False, "--wait", help="Run the scheduler here and show progress bars."),
    json_output: bool = typer.Option(False, "--json", help="Print the outcome as JSON."),
    train_cpus: int = typer.Option(1, "--train-cpus", min=1, help="CPUs per training job."),
    db: str | None = DbOption,
    store: str | None = StoreOption,
) -> None:
    """Record a study and start its scheduler: trials train as runs, every snapshot is evaluated on the
    validation targets with a few episodes, bad trials are pruned, and the chosen configuration's chosen
    snapshot (with its last and its source-best) goes to the held-out targets at the end."""
    from db.session import Database
    from orchestrator.commands.experiments import _available_algorithms, _start_scheduler
    from orchestrator.tune_spec import load_tune
    from orchestrator.tuning import record_tune
    from orchestrator.tuning_status import study_summary

    spec = load_tune(tune_file, available_algorithms=_available_algorithms())
    settings = settings_from(db, store)
    database = Database(settings.db_url)
    outcome = record_tune(database, spec)
    summary = study_summary(database, spec.name)
    assert summary is not None
    console = out_console()
    if json_output:
        print_json({"experiment": spec.name, "created": outcome.created, "study": summary.to_dict()})
    elif outcome.created:
        console.print(
            f"study [bold]{spec.name}[/]: {spec.n_trials} trials, {spec.parallel} at once, over "
            f"{', '.join(p.name for p in spec.search)}; validation on {', '.join(spec.validation)}"
        )
    else:
        console.print(summary.line())
    if summary.finished:
        if not json_output:
            console.print(f"the study is finished; `orch status {spec.name}` shows its result")
        return
    from orchestrator.selecting_jobs import scheduler_alive

    if not outcome.created and scheduler_alive(database, spec.name):
        if not json_output:
            console.print(f"its scheduler is working on it; `orch status {spec.name}` shows its progress")
        return
    _start_scheduler(database, settings, spec.name, wait=wait, quiet=json_output, train_cpus=train_cpus)
