"""`orch submit`, `orch resume`, `orch cancel`."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import typer

from orchestrator.commands.common import (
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


def _database(settings: Settings):  # type: ignore[no-untyped-def]
    from db.session import Database

    return Database(settings.db_url)


def _available_algorithms() -> tuple[str, ...]:
    from workers.config import IMPLEMENTED_ALGORITHMS

    return tuple(IMPLEMENTED_ALGORITHMS)


@shows_errors
def submit_command(
    grid: Path = typer.Argument(..., help="Grid file (YAML).", show_default=False),
    wait: bool = typer.Option(False, "--wait", help="Run the scheduler here and show progress bars."),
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
    from orchestrator.spec import load_grid

    spec = load_grid(grid, available_algorithms=_available_algorithms())
    settings = settings_from(db, store)
    notes = rounding_notes(spec)
    if dry_run:
        _dry_run(spec, settings, notes, json_output=json_output)
        return
    cluster = _cluster(address, settings, wait=wait)  # before anything is written
    if cluster is None:  # a cluster's scheduler checks the store where its runs train
        from db.store import SnapshotStore

        SnapshotStore(settings.store_url).check_writable()

    from orchestrator.experiments import check_inits, record_grid

    if not settings.database_exists():
        check_inits(None, spec, settings.store_url)  # a grid that starts from snapshots needs their database
    database = _database(settings)
    outcome = record_grid(database, spec, store_url=settings.store_url)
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
    job = _start_scheduler(
        database, settings, spec.name, wait=wait, quiet=json_output, train_cpus=train_cpus, cluster=cluster
    )
    if json_output and job is not None:  # the JSON waits for the job's id
        print_json({**summary, "ray_job": {"id": job.job_id, "address": job.address}})


def rounding_notes(spec) -> list[str]:  # type: ignore[no-untyped-def]
    """One line per requested total_timesteps that training rounds up to whole iterations."""
    from workers.config import counted_timesteps_of

    seen: dict[tuple[int, int, int], int] = {}
    for r in spec.runs:
        asked = int(r.config["total_timesteps"])
        counted = counted_timesteps_of(r.config)
        if counted * r.total_iterations != asked:
            seen.setdefault((asked, counted * r.total_iterations, r.total_timesteps), counted)
    notes = []
    for (asked, actual, total), per in seen.items():
        iterations = plural(actual // per, "iteration")
        if actual == total:
            notes.append(
                f"total_timesteps {asked:,} is rounded up to whole iterations: {actual:,} env steps "
                f"({iterations} of {per:,} steps)"
            )
        else:
            notes.append(
                f"total_timesteps {asked:,} (protagonist steps) is rounded up to whole iterations: "
                f"{actual:,} protagonist env steps ({iterations} of {per:,}), {total:,} env steps in all"
            )
    return notes


def _dry_run(spec, settings: Settings, notes: list[str], *, json_output: bool) -> None:  # type: ignore[no-untyped-def]
    from orchestrator.estimate import describe_grid
    from orchestrator.experiments import check_inits, plan_resubmit, refuse_changed

    plan = None
    if settings.database_exists():
        database = existing_database(settings)
        try:
            plan = plan_resubmit(database, spec)
            if plan is not None:
                refuse_changed(spec, plan.changed)
            inits = check_inits(database, spec, settings.store_url)
        finally:
            database.dispose()
    else:
        inits = check_inits(None, spec, settings.store_url)
    if json_output:
        extra = {"notes": notes, "database": settings.db_url, "exists": plan is not None}
        if inits:
            extra["init_from"] = {
                key: {"snapshot_id": i.snapshot_id, "origin": i.origin} for key, i in inits.items()
            }
        if plan is not None:
            extra.update(
                {
                    "new_run_keys": list(plan.new),
                    "existing_run_keys": list(plan.existing),
                    "new_targets": list(plan.new_targets),
                }
            )
        describe_grid(spec, settings, json_output=True, extra=extra)
        return
    describe_grid(spec, settings, json_output=False)
    console = out_console()
    for note in notes:
        console.print(note, markup=False)
    for key, init in inits.items():
        console.print(f"run {key} would start from snapshot {init.snapshot_id}: {init.origin}", markup=False)
    if plan is None:
        console.print(f"new experiment; it would be recorded in {settings.db_url}", markup=False)
        return
    console.print(
        f"experiment {spec.name} exists in {settings.db_url}: {plural(len(plan.new), 'run')} would be new, "
        f"{len(plan.existing):,} exist; {plural(len(plan.new_targets), 'new target')}",
        markup=False,
    )
    from orchestrator.spec import configuration_labels

    new = set(plan.new)
    labels = configuration_labels([r.config for r in spec.runs])
    rows = [
        [r.key, label, str(r.seed), "new" if r.key in new else "exists"]
        for r, label in zip(spec.runs, labels, strict=True)
    ]
    print_table(console, ["run key", "configuration", "seed", "state"], rows)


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
    """Exit 2 if a live scheduler holds the experiment's lease (the scheduler itself checks again)."""
    from db.lease import LeaseHeldError, holder
    from db.queries import get_experiment

    with database.session() as s:
        current = holder(s, get_experiment(s, name).id)
    if current is not None and current.alive():
        raise LeaseHeldError(name, current.pid, current.host)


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


def _cluster(address: str | None, settings: Settings, *, wait: bool):  # type: ignore[no-untyped-def]
    """With --address: the cluster's job server, checked to be there (exit 2 if not); else None."""
    if address is None:
        return None
    from orchestrator.errors import BadInputError
    from orchestrator.scheduler.cluster import check_reachable_settings, connect, normalise_address

    if wait:
        raise BadInputError(
            "--wait runs the scheduler here and --address runs it on the cluster: give one of them",
            hint="with --address, `orch status EXPERIMENT --watch` follows the experiment from here",
        )
    url = normalise_address(address)
    check_reachable_settings(settings)
    return url, connect(url)


def _start_scheduler(  # type: ignore[no-untyped-def]
    database,
    settings: Settings,
    name: str,
    *,
    wait: bool,
    quiet: bool = False,
    train_cpus: int = 1,
    cluster=None,
):  # type: ignore[no-untyped-def]
    """Start the experiment's scheduler: here (--wait), detached here, or as a Ray job (its `RayJob`)."""
    _refuse_if_running(database, name)
    console = out_console()
    if cluster is not None:
        from orchestrator.scheduler.cluster import submit_scheduler

        address, client = cluster
        job, started = submit_scheduler(client, address, settings, name, train_cpus=train_cpus)
        if not started:
            err_console().print(
                f"the Ray job {job.job_id} has not started its scheduler yet; "
                f"`ray job status --address {address} {job.job_id}` says why",
                markup=False,
            )
        if not quiet:
            console.print(f"scheduler submitted as Ray job {job.job_id} on {address}", markup=False)
            console.print(f"its output: `{job.logs_command}`", markup=False)
            console.print(
                f"follow it with `orch status {name}`; results go to {settings.db_url}", markup=False
            )
        return job
    if not wait:
        from orchestrator.scheduler import spawn_detached

        log_path = spawn_detached(settings, name, train_cpus=train_cpus)
        if not quiet:
            console.print(f"scheduler started in the background; log: {log_path}")
            console.print(f"follow it with `orch status {name}`; results go to {settings.db_url}")
        return None

    from orchestrator.progress import RichDisplay
    from orchestrator.scheduler import Scheduler
    from orchestrator.scheduler.registry import hooks_for

    hooks = hooks_for(database, name)
    with RichDisplay(err_console() if quiet else console) as display:
        try:
            status = Scheduler(
                database, settings, name, display=display, train_cpus=train_cpus, hooks=hooks
            ).run()
        except KeyboardInterrupt:
            display.message(f"interrupted; `orch resume {name}` continues where it stopped")
            raise typer.Exit(130) from None
    if not quiet:
        _print_results_location(settings, name, status)
    if status != "finished":
        raise typer.Exit(1)
    return None


def _print_results_location(settings: Settings, name: str, status: str) -> None:
    console = out_console()
    console.print(f"results: {settings.db_url} (snapshots in {settings.store_url})")
    console.print(f"  orch status {name}")
    console.print(f"  orch sql \"SELECT * FROM buffer_results WHERE experiment='{name}' LIMIT 5\"")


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
    address: str | None = AddressOption,
    db: str | None = DbOption,
    store: str | None = StoreOption,
) -> None:
    """Continue unfinished work (after a crash, a reboot or a cancel)."""
    from db.store import SnapshotStore
    from orchestrator.experiments import prepare_resume, retrain_run

    settings = settings_from(db, store)
    database = existing_database(settings)
    with naming_experiment(database, settings, experiment):
        _refuse_if_running(database, experiment)
    cluster = _cluster(address, settings, wait=wait)  # before anything is written
    if cluster is None:  # a cluster's scheduler checks the store where its runs train
        from db.store import SnapshotStore

        SnapshotStore(settings.store_url).check_writable()
    console = out_console()
    for run_id in run:
        retrain = retrain_run(database, experiment, run_id, SnapshotStore(settings.store_url).verify)
        for why in retrain.dropped:
            console.print(f"run {run_id}: dropped {why}")
        console.print(f"run {run_id}: trains again after iteration {retrain.from_iteration}")
    runs, evals = prepare_resume(database, experiment)
    from orchestrator.tuning_status import resume_study

    if runs == 0 and evals == 0 and not resume_study(database, experiment):
        console.print(f"experiment {experiment}: nothing left to do")
        return
    console.print(
        f"experiment {experiment}: {plural(runs, 'run')} to continue, {plural(evals, 'evaluation')} to do"
    )
    _start_scheduler(database, settings, experiment, wait=wait, train_cpus=train_cpus, cluster=cluster)


@shows_errors
def cancel_command(
    experiment: str = typer.Argument(..., help="The experiment to stop."),
    db: str | None = DbOption,
) -> None:
    """Stop an experiment's work; finished results stay. `orch resume` starts it again."""
    from orchestrator.experiments import request_cancel

    settings = settings_from(db)
    database = existing_database(settings)
    with naming_experiment(database, settings, experiment):
        outcome = request_cancel(database, experiment)
    console = out_console()
    if not outcome.changed:
        console.print(
            f"experiment {experiment} is {outcome.status}: nothing to cancel, nothing changed"
            + ("; its results stay as they are" if outcome.status == "finished" else "")
        )
        return
    live = _live_scheduler(database, experiment)
    console.print(
        f"experiment {experiment} cancelled: {plural(outcome.runs_stopped, 'unfinished run')} stopped"
    )
    if live is not None:
        console.print(f"its scheduler (pid {live.pid}) stops its jobs within a few seconds")
