"""What every command shares: settings from flags or the environment, consoles, error display."""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console
from typer.core import TyperArgument, TyperCommand, TyperGroup, TyperOption

from orchestrator.errors import describe_error
from orchestrator.project import existing_database as existing_database  # the commands' names for them
from orchestrator.project import experiment_names as experiment_names
from orchestrator.project import naming_experiment as naming_experiment
from orchestrator.project import unknown_experiment as unknown_experiment
from orchestrator.settings import Settings

F = TypeVar("F", bound=Callable[..., Any])

DbOption = typer.Option(
    None,
    "--db",
    help="Database URL (default: $ORCH_DB_URL, else the nearest orch.db in this directory or a parent).",
)
WAIT_HELP = (
    "Run the scheduler here until the experiment ends: progress bars on a terminal, a line per event "
    "when the output is a log or a pipe."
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
