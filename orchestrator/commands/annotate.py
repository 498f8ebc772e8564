"""`orch tag`, `orch note`: labels and free text on experiments and snapshots; `orch delete`."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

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
from orchestrator.commands.tables import plural
from orchestrator.errors import BadInputError

if TYPE_CHECKING:
    from db.session import Database
    from orchestrator.settings import Settings

SnapshotOption = typer.Option(
    None, "--snapshot", help="A snapshot id of the experiment (buffer_results.snapshot_id) instead of it."
)


def _writable(settings: Settings) -> Database:
    """The existing database, with the tables this version adds created if it predates them."""
    from db.session import Database

    existing_database(settings).dispose()
    return Database(settings.db_url)


@shows_errors
def tag_command(
    experiment: str = typer.Argument(..., help="The experiment."),
    tags: list[str] = typer.Argument(..., help="Tags to add (letters, digits, _ . : -)."),
    snapshot: int | None = SnapshotOption,
    remove: bool = typer.Option(False, "--remove", help="Remove these tags instead."),
    db: str | None = DbOption,
) -> None:
    """Tag an experiment or one of its snapshots (shown by `orch status`)."""
    from orchestrator.experiments import set_tags

    settings = settings_from(db)
    database = _writable(settings)
    with naming_experiment(database, settings, experiment):
        now = set_tags(database, experiment, tags, snapshot_id=snapshot, remove=remove)
    what = experiment if snapshot is None else f"snapshot {snapshot} of {experiment}"
    out_console().print(f"{what} tags: {', '.join(now) or '(none)'}", markup=False)


@shows_errors
def note_command(
    experiment: str = typer.Argument(..., help="The experiment."),
    text: str = typer.Argument(..., help="The note (quote it)."),
    snapshot: int | None = SnapshotOption,
    db: str | None = DbOption,
) -> None:
    """Add a note to an experiment or one of its snapshots (shown by `orch status EXPERIMENT`)."""
    from orchestrator.experiments import add_note

    settings = settings_from(db)
    database = _writable(settings)
    with naming_experiment(database, settings, experiment):
        add_note(database, experiment, text, snapshot_id=snapshot)
    what = experiment if snapshot is None else f"snapshot {snapshot} of {experiment}"
    out_console().print(f"note added to {what}", markup=False)


def interactive() -> bool:
    """Whether a person can answer a question on stdin."""
    return sys.stdin.isatty()


@shows_errors
def delete_command(
    experiment: str = typer.Argument(..., help="The experiment to delete."),
    yes: bool = typer.Option(False, "--yes", "-y", help="Do not ask first."),
    db: str | None = DbOption,
    store: str | None = StoreOption,
) -> None:
    """Delete an experiment: its rows and the snapshot objects no other experiment uses."""
    from db.store import SnapshotStore
    from orchestrator.actions import refuse_if_running
    from orchestrator.experiments import delete_experiment, plan_delete

    settings = settings_from(db, store)
    database = _writable(settings)
    with naming_experiment(database, settings, experiment):
        refuse_if_running(database, experiment)
        plan = plan_delete(database, experiment)
    console = out_console()
    summary = (
        f"experiment {experiment} in {settings.db_url}: {plural(plan.runs, 'run')}, "
        f"{plural(plan.snapshots, 'snapshot')}, {plural(plan.evaluations, 'evaluation')}; "
        f"{plural(len(plan.objects), 'store object')} in {settings.store_url}"
        + (f" ({plan.shared:,} more kept: other experiments use them)" if plan.shared else "")
    )
    if not yes:
        if not interactive():
            raise BadInputError(f"not deleting {summary}", hint="pass --yes to delete without asking")
        console.print(f"this deletes {summary}", markup=False)
        if not typer.confirm("delete it?", default=False):
            console.print("nothing deleted", markup=False)
            raise typer.Exit(1)
    removed = delete_experiment(database, SnapshotStore(settings.store_url), plan)
    console.print(
        f"deleted experiment {experiment}: {plural(plan.runs, 'run')}, {plural(plan.snapshots, 'snapshot')}, "
        f"{plural(removed, 'store object')} removed"
        + (f", {plan.shared:,} kept (other experiments use them)" if plan.shared else ""),
        markup=False,
    )
