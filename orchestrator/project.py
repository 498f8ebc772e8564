"""The database a command works on, and naming its experiments: shared by the CLI and the Python API.

Commands that only read never create a database: `existing_database` says there is none (exit 2 in
the CLI, `BadInputError` from the API) and where it looked.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from db.errors import NotFoundError
from orchestrator.errors import BadInputError
from orchestrator.settings import Settings

if TYPE_CHECKING:
    from db.session import Database


def existing_database(settings: Settings) -> Database:
    """The database a reading command reads; BadInputError naming the URL when there is none (none is
    created)."""
    from db.session import Database

    if not settings.database_exists():
        hint = (
            "run orch in the project directory (where `orch submit` was run), or give --db / $ORCH_DB_URL"
            if settings.db_origin == "new"
            else "check the URL"
        )
        raise BadInputError(f"no database at {settings.where()}", hint=hint)
    path = settings.sqlite_path
    if path is not None and path.stat().st_size == 0:  # opening it would write SQLite's header into it
        raise BadInputError(
            f"{path} is an empty file, not an orch database",
            hint="remove it, or point --db / $ORCH_DB_URL at the project's orch.db",
        )
    return Database(settings.db_url, create=False)


def writable_database(settings: Settings) -> Database:
    """The existing database, with the tables this version adds created if it predates them."""
    from db.session import Database

    existing_database(settings).dispose()
    return Database(settings.db_url)


def experiment_names(database: Database) -> list[str]:
    """Every experiment's name, oldest first."""
    from sqlalchemy import select

    from db.models import Experiment

    with database.session() as s:
        return list(s.scalars(select(Experiment.name).order_by(Experiment.id)))


def unknown_experiment(database: Database, settings: Settings, name: str) -> BadInputError:
    """'no experiment named X in URL', with the names the database does have."""
    names = experiment_names(database)
    shown = ", ".join(names[:20]) + (f", ... ({len(names)} in all)" if len(names) > 20 else "")
    hint = f"experiments there: {shown}" if names else "that database has no experiments yet"
    return BadInputError(
        f"no experiment named {name!r} in {settings.db_url}", hint=hint + "; `orch status` lists them"
    )


def require_experiment(database: Database, settings: Settings, name: str) -> None:
    """BadInputError naming the database and its experiments unless `name` is one of them."""
    if name not in experiment_names(database):
        raise unknown_experiment(database, settings, name)


@contextmanager
def naming_experiment(database: Database, settings: Settings, name: str) -> Iterator[None]:
    """Turn 'no experiment named X' from the layers below into a message naming the database."""
    try:
        yield
    except NotFoundError as exc:
        if f"no experiment named {name!r}" not in str(exc):
            raise
        raise unknown_experiment(database, settings, name) from None
