"""`orch status`: experiments and their runs; `--watch` refreshes a live view until the experiment ends."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import typer
from rich.console import Console

from orchestrator import provenance
from orchestrator.actions import ENDED
from orchestrator.commands.common import (
    DbOption,
    existing_database,
    naming_experiment,
    out_console,
    print_json,
    settings_from,
    shows_errors,
)
from orchestrator.commands.tables import print_table
from orchestrator.errors import BadInputError
from orchestrator.scheduler.cluster import RayJob

if TYPE_CHECKING:
    from db.session import Database


@shows_errors
def status_command(
    experiment: str | None = typer.Argument(None, help="An experiment's name (default: all)."),
    json_output: bool = typer.Option(False, "--json", help="Print JSON for scripts."),
    watch: bool = typer.Option(
        False,
        "--watch",
        "-w",
        help="Refresh a live view of EXPERIMENT's runs until it ends (exit 0 when it finished, 1 otherwise).",
    ),
    interval: float = typer.Option(2.0, "--interval", min=0.05, help="Seconds between refreshes of --watch."),
    db: str | None = DbOption,
) -> None:
    """Runs by state, progress, evaluations done/total, and whether the scheduler is alive."""
    from orchestrator.actions import read_status

    settings = settings_from(db)
    if watch and experiment is None:
        raise BadInputError("--watch needs an experiment's name", hint="`orch status EXPERIMENT --watch`")
    database = existing_database(settings)
    try:
        if watch and experiment is not None:
            with naming_experiment(database, settings, experiment):
                _watch(database, experiment, interval, json_output=json_output)
            return
        with naming_experiment(database, settings, experiment or ""):
            report = read_status(database, experiment)
    finally:
        database.dispose()
    if json_output:
        data = report.documents()
        print_json(data[0] if experiment is not None else data)
        return
    summaries, annotations = report.summaries, report.annotations
    console = out_console()
    if not summaries:
        console.print(
            f"no experiments in {settings.db_url}; start one with `orch submit GRID.yaml`", markup=False
        )
        return
    _print_summaries(console, settings.db_url, summaries, annotations)
    if experiment is not None:
        _print_runs(console, summaries[0], annotations.get(summaries[0].id, {}))
    for study in report.studies.values():
        console.print(study.line(), markup=False)
    for x in summaries:
        if status_text(x) == "interrupted":
            console.print(f"{x.name} was interrupted: `orch resume {x.name}` continues it", markup=False)


def _print_summaries(
    console: Console, db_url: str, summaries: list[Any], annotations: dict[int, Any]
) -> None:
    tagged = any(annotations.get(x.id, {}).get("tags") for x in summaries)
    columns = ["experiment", "status", "runs done", "env steps", "snapshots", "evaluations", "scheduler"]
    if tagged:
        columns.append("tags")
    rows = []
    for x in summaries:
        active = {k: n for k, n in x.runs_by_status.items() if k != "finished"}
        runs = f"{x.runs_by_status.get('finished', 0):,}/{x.runs:,}"
        if active:
            runs += " (" + ", ".join(f"{n:,} {k}" for k, n in sorted(active.items())) + ")"
        row = [
            x.name,
            status_text(x),
            runs,
            f"{si(x.timesteps_done)}/{si(x.total_timesteps)}",
            f"{x.snapshots:,}",
            f"{x.evaluations_done:,}/{x.evaluations_expected:,}" + evaluation_faults(x),
            scheduler_text(x.scheduler),
        ]
        if tagged:
            row.append(", ".join(annotations.get(x.id, {}).get("tags", [])))
        rows.append(row)
    print_table(console, columns, rows, title=f"experiments in {db_url}", right=("snapshots",))


def _print_runs(console: Console, x: Any, annotation: dict[str, Any]) -> None:
    from orchestrator.grid.labels import configuration_labels

    labels = configuration_labels([r.config for r in x.run_details])
    rows = [
        [
            str(r.id),
            label,
            str(r.seed),
            r.status,
            f"{r.iterations_done:,}/{r.total_iterations:,}",
            str(r.attempts),
            _error_cell(r.error, console.is_terminal),
        ]
        for r, label in zip(x.run_details, labels, strict=True)
    ]
    columns = ["run", "configuration", "seed", "status", "iterations", "attempts", "error"]
    if any(r.init_snapshot_id is not None for r in x.run_details):
        columns.insert(3, "starts from")
        for row, r in zip(rows, x.run_details, strict=True):
            row.insert(3, "scratch" if r.init_snapshot_id is None else f"snapshot {r.init_snapshot_id}")
    print_table(
        console,
        columns,
        rows,
        title=f"runs of {x.name}",
        right=("run", "seed", "attempts"),
    )
    for r in x.run_details:  # the origins in full: the table's column names the snapshot only
        if r.init_snapshot_id is not None:
            console.print(
                f"run {r.id} starts from snapshot {r.init_snapshot_id}: {r.init_origin}", markup=False
            )
    console.print(f"submitted with {provenance.one_line(x.provenance)}", markup=False, soft_wrap=False)
    for tag_line in _snapshot_tag_lines(annotation):
        console.print(tag_line, markup=False)
    for note in annotation.get("notes", []):
        where = f" (snapshot {note['snapshot_id']})" if note["snapshot_id"] else ""
        console.print(f"note{where} {note['created_at'][:16]}: {note['text']}", markup=False)
    if x.scheduler is not None:
        sched = x.scheduler
        job = RayJob.parse(sched.log_path)
        if job is not None:
            where = f"; Ray job {job.job_id}, its output: `{job.logs_command}`"
        else:
            where = f"; log: {sched.log_path}" if sched.log_path else ""
        console.print(
            f"scheduler pid {sched.pid} on {sched.host}, last heartbeat {sched.heartbeat_age_s:.0f}s ago"
            + where,
            markup=False,
        )


ERROR_CELL = 80
"""characters of a run's error a terminal's table shows (`orch status EXP | cat` shows it whole)"""


def _error_cell(error: str | None, terminal: bool) -> str:
    text = " ".join((error or "").split())
    if terminal and len(text) > ERROR_CELL:
        return text[: ERROR_CELL - 1] + "…"
    return text


def _snapshot_tag_lines(annotation: dict[str, Any]) -> list[str]:
    lines = []
    if annotation.get("tags"):
        lines.append("tags: " + ", ".join(annotation["tags"]))
    for snap, tags in sorted(annotation.get("snapshot_tags", {}).items()):
        lines.append(f"snapshot {snap} tags: {', '.join(tags)}")
    return lines


def evaluation_faults(x: Any) -> str:
    """' (2 non-finite, 1 failed)' for evaluations that gave no usable return; '' when there are none."""
    faults = [
        f"{n} {what}"
        for n, what in ((x.evaluations_non_finite, "non-finite"), (x.evaluations_failed, "failed"))
        if n
    ]
    return f" ({', '.join(faults)})" if faults else ""


def si(n: int) -> str:
    for unit, size in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if n >= size:
            return f"{n / size:.3g}{unit}"
    return str(n)


def status_text(summary: Any) -> str:
    """A running experiment whose scheduler is gone is interrupted, whatever the row says."""
    sched = summary.scheduler
    if summary.status in ("running", "pending") and sched is not None and not sched.alive:
        return "interrupted"
    return summary.status


def scheduler_text(sched: Any) -> str:
    if sched is None:
        return "never started"
    if sched.alive:
        job = RayJob.parse(sched.log_path)
        return f"alive (pid {sched.pid}" + (f", Ray job {job.job_id})" if job else ")")
    if sched.stopped_at is not None:
        return "stopped"
    return f"dead (no heartbeat for {sched.heartbeat_age_s:.0f}s)"


# --- the live view ---------------------------------------------------------------------------------

MAX_LIVE_RUNS = 20


def live_view(database: Database, name: str) -> tuple[str, list[str], list[str], list[list[str]]]:
    """(status, header lines, columns, rows) of one refresh of `orch status EXP --watch`."""
    from db.queries import experiment_summaries, latest_train_metrics

    with database.session() as s:
        x = experiment_summaries(s, name, with_runs=True)[0]
        shown = [r for r in x.run_details if r.status == "running"][:MAX_LIVE_RUNS]
        metrics = latest_train_metrics(s, [r.id for r in shown])
    status = status_text(x)
    done = x.runs_by_status.get("finished", 0)
    header = [
        f"{x.name}: {status}; runs {done:,}/{x.runs:,} finished"
        + "".join(f", {n:,} {k}" for k, n in sorted(x.runs_by_status.items()) if k != "finished")
        + f"; evaluations {x.evaluations_done:,}/{x.evaluations_expected:,}{evaluation_faults(x)}"
        + f"; scheduler {scheduler_text(x.scheduler)}"
    ]
    rows = []
    for r in shown:
        m = metrics.get(r.id)
        rate = m.steps_per_s if m is not None else None
        left = max(r.total_timesteps - r.timesteps_done, 0)
        rows.append(
            [
                str(r.id),
                f"{r.iterations_done:,}/{r.total_iterations:,}",
                "" if m is None or m.train_return is None else f"{m.train_return:,.1f}",
                "" if not rate else f"{rate:,.0f}",
                "" if not rate else _duration(left / rate),
            ]
        )
    running = sum(1 for r in x.run_details if r.status == "running")
    if running > len(shown):
        header.append(f"showing {len(shown)} of {running} running runs")
    return status, header, ["run", "iteration", "train return", "steps/s", "ETA"], rows


def _duration(seconds: float) -> str:
    s = round(seconds)
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


def _watch(database: Database, name: str, interval: float, *, json_output: bool) -> None:
    console = out_console()
    last: Any = None
    while True:
        status, header, columns, rows = live_view(database, name)
        if status in ENDED:
            # the view's queries are not one snapshot on SQLite: a scheduler that stopped between
            # them looks like an interruption, so an end is read twice
            status, header, columns, rows = live_view(database, name)
        if json_output:
            current: Any = {
                "status": status,
                "summary": header,
                "runs": [dict(zip(columns, r, strict=True)) for r in rows],
            }
        else:
            current = (header, rows)
        if current != last:  # on a terminal and in a log alike: print a refresh only when it changed
            if json_output:
                print_json(current)
            else:
                if console.is_terminal:
                    console.clear()
                for line in header:
                    console.print(line, markup=False)
                if rows:
                    print_table(console, columns, rows, right=("run", "train return", "steps/s"))
            last = current
        if status in ENDED:
            if not json_output:
                console.print(f"experiment {name} {status}", markup=False)
            raise typer.Exit(0 if status == "finished" else 1)
        time.sleep(interval)
