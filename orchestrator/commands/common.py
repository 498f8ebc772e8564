"""What every command shares: settings from flags or the environment, consoles, error display."""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console

from orchestrator.errors import describe_error
from orchestrator.settings import Settings

F = TypeVar("F", bound=Callable[..., Any])

DbOption = typer.Option(None, "--db", help="Database URL (default: $ORCH_DB_URL or sqlite:///orch.db).")
StoreOption = typer.Option(
    None, "--store", help="Snapshot store URL (default: $ORCH_STORE_URL or file://./orch-store)."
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


def print_json(data: Any) -> None:
    sys.stdout.write(json.dumps(data, indent=2, default=str) + "\n")
