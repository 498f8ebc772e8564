"""`orch submit`, `orch resume`, `orch cancel`."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from orchestrator.commands.common import (
    WAIT_HELP,
    DbOption,
    StoreOption,
    err_console,
    existing_database,
    naming_experiment,
    out_console,
    print_json,
    settings_from,
    shows_errors,
)
from orchestrator.commands.tables import plural, print_table
from orchestrator.settings import Settings

if TYPE_CHECKING:
    from db.session import Database
    from orchestrator.actions import Cluster, Started, SubmitPlan
    from orchestrator.grid.spec import GridSpec

TrainCpusOption = typer.Option(
    1,
    "--train-cpus",
    min=1,
    help="CPUs per training job: its envs step in that many processes (evaluation jobs take 1 each).",
)
AddressOption = typer.Option(
    None,
    "--address",
    help="Run the scheduler on this Ray cluster as a Ray job: its job server (dashboard) address, "
    "http://HEAD:8265 or HEAD:8265, as `ray job submit --address` takes it.",
    show_default=False,
)


def _available_algorithms() -> tuple[str, ...]:
    from orchestrator.actions import available_algorithms

    return available_algorithms()


@shows_errors
def submit_command(
    grid: Path = typer.Argument(..., help="Grid file (YAML).", show_default=False),
    wait: bool = typer.Option(False, "--wait", help=WAIT_HELP),
    dry_run: bool = typer.Option(
        False,
        "--dry-run",
        help="Show what the grid expands to (and, for an existing name, which runs are new).",
    ),
    json_output: bool = typer.Option(False, "--json", help="Print the outcome as JSON."),
    train_cpus: int = TrainCpusOption,
    address: str | None = AddressOption,
    db: str | None = DbOption,
    store: str | None = StoreOption,
) -> None:
    """Record an experiment from a grid file and start its work."""
    from orchestrator import actions

    spec = actions.grid_spec(grid)
    settings = settings_from(db, store)
    if dry_run:
        plan = actions.plan_submit(spec, settings)
        _dry_run(spec, plan, settings, json_output=json_output, train_cpus=train_cpus)
        return
    notes = actions.rounding_notes(spec)
    cluster = actions.check_cluster(address, settings, wait=wait)  # before anything is written
    actions.check_store(settings, cluster)
    database, outcome = actions.record_submission(spec, settings)
    console = out_console()
    summary = {
        "experiment": outcome.experiment,
        "database": settings.db_url,
        "created": outcome.created,
        "new_runs": outcome.new_runs,
        "existing_runs": outcome.existing_runs,
        "new_targets": outcome.new_targets,
        "notes": notes,
    }
    if json_output and (cluster is None or not outcome.changed):
        print_json(summary)
    elif not json_output:
        for note in notes:
            console.print(note, markup=False)
        if outcome.created:
            console.print(
                f"experiment [bold]{spec.name}[/]: {plural(outcome.new_runs, 'run')}, "
                f"{plural(len(spec.evaluate.targets), 'target')}; results go to {settings.db_url}"
            )
        elif outcome.changed:
            console.print(
                f"experiment [bold]{spec.name}[/] exists: {plural(outcome.new_runs, 'new run')}, "
                f"{outcome.existing_runs:,} already there, {plural(outcome.new_targets, 'new target')}"
            )
        else:
            console.print(
                f"experiment [bold]{spec.name}[/] exists and this grid adds nothing new "
                f"({plural(outcome.existing_runs, 'run')} already recorded)"
            )
    if not outcome.changed:
        if not json_output:
            _say_whats_next(database, settings, spec.name)
        return
    started = start_scheduler(
        database, settings, spec.name, wait=wait, quiet=json_output, train_cpus=train_cpus, cluster=cluster
    )
    if json_output and started.job is not None:  # the JSON waits for the job's id
        print_json({**summary, "ray_job": {"id": started.job.job_id, "address": started.job.address}})


def _dry_run(
    spec: GridSpec, plan: SubmitPlan, settings: Settings, *, json_output: bool, train_cpus: int = 1
) -> None:
    """Print what `plan_submit` found: the grid's estimate (with `train_cpus` CPUs a training job),
    its notes, and for an existing name which runs would be new."""
    from orchestrator.commands.dry_run import describe_grid

    if json_output:
        describe_grid(spec, settings, json_output=True, extra=plan.to_dict(), train_cpus=train_cpus)
        return
    describe_grid(spec, settings, json_output=False, train_cpus=train_cpus)
    console = out_console()
    for note in plan.notes:
        console.print(note, markup=False)
    for key, init in plan.inits.items():
        console.print(f"run {key} would start from snapshot {init.snapshot_id}: {init.origin}", markup=False)
    existing = plan.existing
    if existing is None:
        console.print(f"new experiment; it would be recorded in {settings.db_url}", markup=False)
        return
    console.print(
        f"experiment {spec.name} exists in {settings.db_url}: {plural(len(existing.new), 'run')} would be "
        f"new, {len(existing.existing):,} exist; {plural(len(existing.new_targets), 'new target')}",
        markup=False,
    )
    from orchestrator.grid.labels import configuration_labels

    new = set(existing.new)
    labels = configuration_labels([r.config for r in spec.runs])
    rows = [
        [r.key, label, str(r.seed), "new" if r.key in new else "exists"]
        for r, label in zip(spec.runs, labels, strict=True)
    ]
    print_table(console, ["run key", "configuration", "seed", "state"], rows)


def _say_whats_next(database: Database, settings: Settings, name: str) -> None:
    from db.queries import experiment_summaries

    with database.session() as s:
        summary = experiment_summaries(s, name)[0]
    console = out_console()
    if summary.scheduler is not None and summary.scheduler.alive:
        console.print(
            f"its scheduler is working on it (pid {summary.scheduler.pid}); see `orch status {name}`"
        )
    elif summary.status != "finished":
        console.print(f"it is {summary.status}; `orch resume {name}` continues its unfinished work")
    else:
        console.print(
            f"it is finished; results: `orch sql \"SELECT * FROM buffer_results WHERE experiment='{name}'\"`"
        )


def start_scheduler(
    database: Database,
    settings: Settings,
    name: str,
    *,
    wait: bool,
    quiet: bool = False,
    train_cpus: int = 1,
    cluster: Cluster | None = None,
) -> Started:
    """Start the experiment's scheduler (here with --wait, detached, or as a Ray job) and say so; a
    scheduler run here that does not finish the experiment exits 1 (130 when interrupted)."""
    from orchestrator import actions
    from orchestrator.progress import display_for

    console = out_console()
    if not wait:
        started = actions.start_scheduler(
            database, settings, name, wait=False, train_cpus=train_cpus, cluster=cluster
        )
        if started.job is not None:
            job = started.job
            if not started.job_started:
                err_console().print(
                    f"the Ray job {job.job_id} has not started its scheduler yet; "
                    f"`ray job status --address {job.address} {job.job_id}` says why",
                    markup=False,
                )
            if not quiet:
                console.print(f"scheduler submitted as Ray job {job.job_id} on {job.address}", markup=False)
                console.print(f"its output: `{job.logs_command}`", markup=False)
                console.print(
                    f"follow it with `orch status {name}`; results go to {settings.db_url}", markup=False
                )
        elif not quiet:
            console.print(f"scheduler started in the background; log: {started.log_path}")
            console.print(f"follow it with `orch status {name}`; results go to {settings.db_url}")
        return started
    with display_for(err_console() if quiet else console) as display:
        try:
            started = actions.start_scheduler(
                database, settings, name, wait=True, display=display, train_cpus=train_cpus
            )
        except KeyboardInterrupt:
            display.message(f"interrupted; `orch resume {name}` continues where it stopped")
            raise typer.Exit(130) from None
    if not quiet:
        _print_results_location(settings, name, started)
    if started.status != "finished":
        raise typer.Exit(1)
    return started


def _print_results_location(settings: Settings, name: str, started: Started) -> None:
    console = out_console()
    console.print(f"results: {settings.db_url} (snapshots in {settings.store_url})")
    console.print(f"  orch status {name}")
    console.print(f"  orch sql \"SELECT * FROM buffer_results WHERE experiment='{name}' LIMIT 5\"")
    if started.log_path is not None:
        console.print(f"  its log: {started.log_path}", markup=False)


@shows_errors
def resume_command(
    experiment: str = typer.Argument(..., help="The experiment to continue."),
    wait: bool = typer.Option(False, "--wait", help=WAIT_HELP),
    train_cpus: int = TrainCpusOption,
    run: list[int] = typer.Option(
        [],
        "--run",
        help="Also train this run again (even if it finished) from its last snapshot before the first "
        "one that does not verify; repeatable.",
    ),
    address: str | None = AddressOption,
    db: str | None = DbOption,
    store: str | None = StoreOption,
) -> None:
    """Continue unfinished work (after a crash, a reboot or a cancel)."""
    from orchestrator import actions

    settings = settings_from(db, store)
    database = existing_database(settings)
    with naming_experiment(database, settings, experiment):
        actions.refuse_if_running(database, experiment)
    cluster = actions.check_cluster(address, settings, wait=wait)  # before anything is written
    actions.check_store(settings, cluster)
    console = out_console()
    plan = actions.prepare_resume(database, settings, experiment, run)
    for retrain in plan.retrained:
        for why in retrain.dropped:
            console.print(f"run {retrain.run_id}: dropped {why}")
        console.print(f"run {retrain.run_id}: trains again after iteration {retrain.from_iteration}")
    if plan.nothing_to_do:
        console.print(f"experiment {experiment}: nothing left to do")
        return
    console.print(
        f"experiment {experiment}: {plural(plan.runs, 'run')} to continue, "
        f"{plural(plan.evaluations, 'evaluation')} to do"
    )
    start_scheduler(database, settings, experiment, wait=wait, train_cpus=train_cpus, cluster=cluster)


@shows_errors
def cancel_command(
    experiment: str = typer.Argument(..., help="The experiment to stop."),
    db: str | None = DbOption,
) -> None:
    """Stop an experiment's work; finished results stay. `orch resume` starts it again."""
    from orchestrator.actions import cancel

    settings = settings_from(db)
    database = existing_database(settings)
    with naming_experiment(database, settings, experiment):
        outcome = cancel(database, experiment)
    console = out_console()
    if not outcome.changed:
        console.print(
            f"experiment {experiment} is {outcome.status}: nothing to cancel, nothing changed"
            + ("; its results stay as they are" if outcome.status == "finished" else "")
        )
        return
    console.print(
        f"experiment {experiment} cancelled: {plural(outcome.runs_stopped, 'unfinished run')} stopped"
    )
    if outcome.scheduler_pid is not None:
        console.print(f"its scheduler (pid {outcome.scheduler_pid}) stops its jobs within a few seconds")
