"""`orch sql`: read-only SQL over the results database."""

from __future__ import annotations

import csv
import sys

import typer
from rich.table import Table

from orchestrator.commands.common import DbOption, fail, out_console, print_json, settings_from, shows_errors
from orchestrator.errors import EXIT_BAD_INPUT, EXIT_FAILURE


@shows_errors
def sql_command(
    query: str = typer.Argument(..., help="One SELECT (or WITH ... SELECT) statement."),
    csv_output: bool = typer.Option(False, "--csv", help="Print CSV."),
    json_output: bool = typer.Option(False, "--json", help="Print a JSON list of rows."),
    db: str | None = DbOption,
) -> None:
    """Run one read-only query; writes of any kind are refused (exit code 2) and change nothing."""
    from db.readonly import QueryError, ReadOnlyViolation, run_readonly_query

    if csv_output and json_output:
        raise fail("--csv and --json exclude each other", code=EXIT_BAD_INPUT)
    settings = settings_from(db)
    try:
        columns, rows = run_readonly_query(settings.db_url, query)
    except ReadOnlyViolation as exc:  # one line: the message says what is allowed
        raise fail(str(exc), code=EXIT_BAD_INPUT) from None
    except QueryError as exc:
        raise fail(str(exc), code=EXIT_FAILURE) from None
    if json_output:
        print_json([dict(zip(columns, r, strict=True)) for r in rows])
    elif csv_output:
        writer = csv.writer(sys.stdout, lineterminator="\n")
        writer.writerow(columns)
        writer.writerows(rows)
    else:
        table = Table(*columns)
        for r in rows:
            table.add_row(*("" if v is None else f"{v:.6g}" if isinstance(v, float) else str(v) for v in r))
        out_console().print(table)
        out_console().print(f"{len(rows)} rows", style="dim")
