"""What every command shares: settings from flags or the environment, consoles, error display."""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, TypeVar

import typer
from rich.console import Console
from typer.core import TyperArgument, TyperCommand, TyperGroup, TyperOption

from db.errors import NotFoundError
from orchestrator.errors import BadInputError, describe_error
from orchestrator.settings import Settings

if TYPE_CHECKING:
    from db.session import Database

F = TypeVar("F", bound=Callable[..., Any])

DbOption = typer.Option(
    None,
    "--db",
    help="Database URL (default: $ORCH_DB_URL, else the nearest orch.db in this directory or a parent).",
)
StoreOption = typer.Option(
    None,
    "--store",
    help="Snapshot store URL (default: $ORCH_STORE_URL, else orch-store/ beside the database).",
)


def out_console() -> Console:
    return Console(file=sys.stdout, highlight=False, soft_wrap=True)


def err_console() -> Console:
    return Console(file=sys.stderr, highlight=False, soft_wrap=True)


def fail(message: str, hint: str | None = None, code: int = 1) -> typer.Exit:
    err = err_console()
    err.print(f"[bold red]error:[/] {message}", markup=True, highlight=False)
    if hint:
        err.print(f"hint: {hint}", markup=False)
    return typer.Exit(code)


def shows_errors(fn: F) -> F:
    """Turn the project's exceptions into one line on stderr (plus a hint) and an exit code."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except Exception as exc:
            shown = describe_error(exc)
            if shown is None:
                raise
            raise fail(shown.message, shown.hint, shown.exit_code) from None

    return wrapper  # type: ignore[return-value]


def settings_from(db: str | None, store: str | None = None) -> Settings:
    return Settings.resolve(db_url=db, store_url=store)


def existing_database(settings: Settings) -> Database:
    """The database a reading command reads; exit 2 naming the URL when there is none (none is created)."""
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


def experiment_names(database: Database) -> list[str]:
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


@contextmanager
def naming_experiment(database: Database, settings: Settings, name: str) -> Iterator[None]:
    """Turn 'no experiment named X' from the layers below into a message naming the database."""
    try:
        yield
    except NotFoundError as exc:
        if f"no experiment named {name!r}" not in str(exc):
            raise
        raise unknown_experiment(database, settings, name) from None


COMPACT_JSON_BYTES = 1_000_000
"""past this size JSON output is written compact: the indented form needs Python's slow pure-Python encoder"""


def print_json(data: Any) -> None:
    text = json.dumps(data, default=str)
    if len(text) <= COMPACT_JSON_BYTES:
        text = json.dumps(data, indent=2, default=str)
    sys.stdout.write(text + "\n")


class _PlainFlags:
    """Help without a type after flags: `--wait`, not `--wait <bool>`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        for param in self.params:  # type: ignore[attr-defined]
            if isinstance(param, TyperOption) and param.is_flag and param.metavar is None:
                param.metavar = ""

    def get_help_option(self, ctx: Any) -> Any:
        option = super().get_help_option(ctx)  # type: ignore[misc]
        if option is not None and option.metavar is None:
            option.metavar = ""
        return option


class OrchCommand(_PlainFlags, TyperCommand):
    """A command whose help shows flags without a type and arguments as `GRID` / `[EXPERIMENT]`."""

    def collect_usage_pieces(self, ctx: Any) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for param in self.get_params(ctx):
            if isinstance(param, TyperArgument):
                name = (param.metavar or param.name or "").upper()
                pieces.append(name if param.required else f"[{name}]")
        return pieces


class OrchGroup(_PlainFlags, TyperGroup):
    """The `orch` group, its flags shown as the commands' are."""
