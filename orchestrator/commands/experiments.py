"""`orch submit`, `orch status`, `orch resume`, `orch cancel`."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import typer
from rich.table import Table

from orchestrator.commands.common import (
    DbOption,
    StoreOption,
    err_console,
    out_console,
    print_json,
    settings_from,
    shows_errors,
)
from orchestrator.errors import BadInputError
from orchestrator.settings import Settings

TrainCpusOption = typer.Option(
    1,
    "--train-cpus",
    min=1,
    help="CPUs per training job: its envs step in that many processes (evaluation jobs take 1 each).",
)


def _database(settings: Settings):  # type: ignore[no-untyped-def]
    from db.session import Database

    return Database(settings.db_url)


def _available_algorithms() -> tuple[str, ...]:
    from workers.train import IMPLEMENTED_ALGORITHMS

    return tuple(IMPLEMENTED_ALGORITHMS)


@shows_errors
def submit_command(
    grid: Path = typer.Argument(..., help="Grid file (YAML).", show_default=False),
    wait: bool = typer.Option(False, "--wait", help="Run the scheduler here and show progress bars."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Show what the grid expands to; change nothing."),
    json_output: bool = typer.Option(False, "--json", help="Print the outcome as JSON."),
    train_cpus: int = TrainCpusOption,
    db: str | None = DbOption,
    store: str | None = StoreOption,
) -> None:
    """Record an experiment from a grid file and start its work."""
    from orchestrator.spec import load_grid

    spec = load_grid(grid, available_algorithms=_available_algorithms())
    settings = settings_from(db, store)
    if dry_run:
        from orchestrator.estimate import describe_grid

        describe_grid(spec, settings, json_output=json_output)
        return

    from orchestrator.experiments import record_grid

    database = _database(settings)
    outcome = record_grid(database, spec)
    console = out_console()
    if json_output:
        print_json(
            {
                "experiment": outcome.experiment,
                "created": outcome.created,
                "new_runs": outcome.new_runs,
                "existing_runs": outcome.existing_runs,
                "new_targets": outcome.new_targets,
            }
        )
    elif outcome.created:
        console.print(
            f"experiment [bold]{spec.name}[/]: {outcome.new_runs} runs, {len(spec.evaluate.targets)} targets"
        )
    elif outcome.changed:
        console.print(
            f"experiment [bold]{spec.name}[/] exists: {outcome.new_runs} new runs, "
            f"{outcome.existing_runs} already there, {outcome.new_targets} new targets"
        )
    else:
        console.print(
            f"experiment [bold]{spec.name}[/] exists and this grid adds nothing new "
            f"({outcome.existing_runs} runs already recorded)"
        )
        _say_whats_next(database, settings, spec.name)
        return
    _start_scheduler(database, settings, spec.name, wait=wait, quiet=json_output, train_cpus=train_cpus)


def _say_whats_next(database, settings: Settings, name: str) -> None:  # type: ignore[no-untyped-def]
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


def _live_scheduler(database, name: str):  # type: ignore[no-untyped-def]
    from db.queries import experiment_summaries

    with database.session() as s:
        sched = experiment_summaries(s, name)[0].scheduler
    if sched is None or not sched.alive:
        return None
    if sched.host == socket.gethostname() and not _pid_alive(sched.pid):
        return None
    return sched


def _refuse_if_running(database, name: str) -> None:  # type: ignore[no-untyped-def]
    live = _live_scheduler(database, name)
    if live is not None:
        raise BadInputError(
            f"experiment {name!r} already has a running scheduler (pid {live.pid} on {live.host})",
            hint=f"`orch status {name}` shows its progress",
        )


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a killed process nobody has reaped yet is a zombie: dead for our purposes
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return True


def _start_scheduler(  # type: ignore[no-untyped-def]
    database, settings: Settings, name: str, *, wait: bool, quiet: bool = False, train_cpus: int = 1
) -> None:
    _refuse_if_running(database, name)
    console = out_console()
    if not wait:
        from orchestrator.scheduler import spawn_detached

        log_path = spawn_detached(settings, name, train_cpus=train_cpus)
        if not quiet:
            console.print(f"scheduler started in the background; log: {log_path}")
            console.print(f"follow it with `orch status {name}`; results go to {settings.db_url}")
        return

    from orchestrator.progress import RichDisplay
    from orchestrator.scheduler import Scheduler

    with RichDisplay(err_console() if quiet else console) as display:
        try:
            status = Scheduler(database, settings, name, display=display, train_cpus=train_cpus).run()
        except KeyboardInterrupt:
            display.message(f"interrupted; `orch resume {name}` continues where it stopped")
            raise typer.Exit(130) from None
    if not quiet:
        _print_results_location(settings, name, status)
    if status != "finished":
        raise typer.Exit(1)


def _print_results_location(settings: Settings, name: str, status: str) -> None:
    console = out_console()
    console.print(f"results: {settings.db_url} (snapshots in {settings.store_url})")
    console.print(f"  orch status {name}")
    console.print(f"  orch sql \"SELECT * FROM buffer_results WHERE experiment='{name}' LIMIT 5\"")


def _evaluation_faults(x) -> str:  # type: ignore[no-untyped-def]
    faults = [
        f"{n} {what}"
        for n, what in ((x.evaluations_non_finite, "non-finite"), (x.evaluations_failed, "failed"))
        if n
    ]
    return f" ({', '.join(faults)})" if faults else ""


@shows_errors
def status_command(
    experiment: str | None = typer.Argument(None, help="An experiment's name (default: all)."),
    json_output: bool = typer.Option(False, "--json", help="Print JSON for scripts."),
    db: str | None = DbOption,
) -> None:
    """Runs by state, progress, evaluations done/total, and whether the scheduler is alive."""
    from db.queries import experiment_summaries

    settings = settings_from(db)
    database = _database(settings)
    with database.session() as s:
        summaries = experiment_summaries(s, experiment, with_runs=experiment is not None)
    if json_output:
        data = [x.to_dict() for x in summaries]
        print_json(data[0] if experiment is not None else data)
        return
    console = out_console()
    if not summaries:
        console.print("no experiments yet; start one with `orch submit GRID.yaml`")
        return
    table = Table(title=f"experiments in {settings.db_url}")
    for col in ("experiment", "status", "runs done", "env steps", "snapshots", "evaluations", "scheduler"):
        table.add_column(col, overflow="fold")
    for x in summaries:
        active = {k: n for k, n in x.runs_by_status.items() if k != "finished"}
        runs = f"{x.runs_by_status.get('finished', 0)}/{x.runs}"
        if active:
            runs += " (" + ", ".join(f"{n} {k}" for k, n in sorted(active.items())) + ")"
        table.add_row(
            x.name,
            _status_text(x),
            runs,
            f"{_si(x.timesteps_done)}/{_si(x.total_timesteps)}",
            str(x.snapshots),
            f"{x.evaluations_done}/{x.evaluations_expected}" + _evaluation_faults(x),
            _scheduler_text(x.scheduler),
        )
    console.print(table)
    if experiment is not None:
        x = summaries[0]
        from orchestrator.spec import configuration_labels

        runs_table = Table(title=f"runs of {x.name}")
        for col in ("run", "configuration", "seed", "status", "iterations", "attempts", "error"):
            runs_table.add_column(col, overflow="fold")
        labels = configuration_labels([r.config for r in x.run_details])
        for r, label in zip(x.run_details, labels, strict=True):
            runs_table.add_row(
                str(r.id),
                label,
                str(r.seed),
                r.status,
                f"{r.iterations_done}/{r.total_iterations}",
                str(r.attempts),
                (r.error or "")[:80],
            )
        console.print(runs_table)
        if x.scheduler is not None:
            sched = x.scheduler
            console.print(
                f"scheduler pid {sched.pid} on {sched.host}, last heartbeat {sched.heartbeat_age_s:.0f}s ago"
                + (f"; log: {sched.log_path}" if sched.log_path else "")
            )
    interrupted = [x.name for x in summaries if _status_text(x) == "interrupted"]
    for name in interrupted:
        console.print(f"{name} was interrupted: `orch resume {name}` continues it")


def _si(n: int) -> str:
    for unit, size in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if n >= size:
            return f"{n / size:.3g}{unit}"
    return str(n)


def _status_text(summary) -> str:  # type: ignore[no-untyped-def]
    """A running experiment whose scheduler is gone is interrupted, whatever the row says."""
    sched = summary.scheduler
    if summary.status in ("running", "pending") and sched is not None and not sched.alive:
        return "interrupted"
    return summary.status


def _scheduler_text(sched) -> str:  # type: ignore[no-untyped-def]
    if sched is None:
        return "never started"
    if sched.alive:
        return f"alive (pid {sched.pid})"
    if sched.stopped_at is not None:
        return "stopped"
    return f"dead (no heartbeat for {sched.heartbeat_age_s:.0f}s)"


@shows_errors
def resume_command(
    experiment: str = typer.Argument(..., help="The experiment to continue."),
    wait: bool = typer.Option(False, "--wait", help="Run the scheduler here and show progress bars."),
    train_cpus: int = TrainCpusOption,
    run: list[int] = typer.Option(
        [],
        "--run",
        help="Also train this run again (even if it finished) from its last snapshot before the first "
        "one that does not verify; repeatable.",
    ),
    db: str | None = DbOption,
    store: str | None = StoreOption,
) -> None:
    """Continue unfinished work (after a crash, a reboot or a cancel)."""
    from db.store import SnapshotStore
    from orchestrator.experiments import prepare_resume, retrain_run

    settings = settings_from(db, store)
    database = _database(settings)
    _refuse_if_running(database, experiment)
    console = out_console()
    for run_id in run:
        retrain = retrain_run(database, experiment, run_id, SnapshotStore(settings.store_url).verify)
        for why in retrain.dropped:
            console.print(f"run {run_id}: dropped {why}")
        console.print(f"run {run_id}: trains again after iteration {retrain.from_iteration}")
    runs, evals = prepare_resume(database, experiment)
    if runs == 0 and evals == 0:
        console.print(f"experiment {experiment}: nothing left to do")
        return
    console.print(f"experiment {experiment}: {runs} runs to continue, {evals} evaluations to do")
    _start_scheduler(database, settings, experiment, wait=wait, train_cpus=train_cpus)


@shows_errors
def cancel_command(
    experiment: str = typer.Argument(..., help="The experiment to stop."),
    db: str | None = DbOption,
) -> None:
    """Stop an experiment's work; finished results stay. `orch resume` starts it again."""
    from orchestrator.experiments import request_cancel

    settings = settings_from(db)
    database = _database(settings)
    n = request_cancel(database, experiment)
    live = _live_scheduler(database, experiment)
    console = out_console()
    console.print(f"experiment {experiment} cancelled: {n} unfinished runs stopped")
    if live is not None:
        console.print(f"its scheduler (pid {live.pid}) stops its jobs within a few seconds")
