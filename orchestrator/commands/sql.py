"""`orch sql`: read-only SQL over the results database."""

from __future__ import annotations

import csv
import sys

import typer
from rich.table import Table

from orchestrator.commands.common import DbOption, fail, out_console, print_json, settings_from, shows_errors
from orchestrator.errors import EXIT_BAD_INPUT


@shows_errors
def sql_command(
    query: str = typer.Argument(..., help="One SELECT (or WITH ... SELECT) statement."),
    csv_output: bool = typer.Option(False, "--csv", help="Print CSV."),
    json_output: bool = typer.Option(False, "--json", help="Print a JSON list of rows."),
    db: str | None = DbOption,
) -> None:
    """Run one read-only query; writes of any kind are refused (exit code 2) and change nothing."""
    from db.readonly import run_readonly_query

    if csv_output and json_output:
        raise fail("--csv and --json exclude each other", code=EXIT_BAD_INPUT)
    settings = settings_from(db)
    columns, rows = run_readonly_query(settings.db_url, query)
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
