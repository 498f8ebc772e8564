"""`orch sql`: read-only SQL over the results database."""

from __future__ import annotations

import csv
import json
import sys

import typer
from rich.table import Table

from orchestrator.commands.common import DbOption, fail, out_console, settings_from, shows_errors
from orchestrator.errors import EXIT_BAD_INPUT

MAX_TABLE_ROWS = 1000
"""rows the table output shows by default; --csv and --json print every row"""


@shows_errors
def sql_command(
    query: str = typer.Argument(..., help="One SELECT (or WITH ... SELECT) statement."),
    csv_output: bool = typer.Option(False, "--csv", help="Print CSV (every row, streamed)."),
    json_output: bool = typer.Option(
        False, "--json", help="Print a JSON list of rows (every row, streamed)."
    ),
    timeout: float = typer.Option(
        60.0,
        "--timeout",
        min=0.001,
        help="Stop the query after this many seconds (reading its rows included).",
    ),
    max_rows: int = typer.Option(
        MAX_TABLE_ROWS, "--max-rows", min=1, help="Most rows the table shows (the rest are counted)."
    ),
    db: str | None = DbOption,
) -> None:
    """Run one read-only query; writes of any kind are refused (exit code 2) and change nothing."""
    from db.readonly import stream_readonly_query

    if csv_output and json_output:
        raise fail("--csv and --json exclude each other", code=EXIT_BAD_INPUT)
    settings = settings_from(db)
    with stream_readonly_query(settings.db_url, query, timeout_s=timeout) as (columns, rows):
        if json_output:
            out, n = sys.stdout, 0
            out.write("[")
            for n, r in enumerate(rows, 1):
                out.write(
                    ("," if n > 1 else "")
                    + "\n  "
                    + json.dumps(dict(zip(columns, r, strict=True)), default=str)
                )
            out.write("\n]\n" if n else "]\n")
        elif csv_output:
            writer = csv.writer(sys.stdout, lineterminator="\n")
            writer.writerow(columns)
            writer.writerows(rows)
        else:
            shown = [r for _, r in zip(range(max_rows), rows, strict=False)]
            hidden = sum(1 for _ in rows)
            table = Table(*columns)
            for r in shown:
                table.add_row(
                    *("" if v is None else f"{v:.6g}" if isinstance(v, float) else str(v) for v in r)
                )
            out_console().print(table)
            if hidden:
                out_console().print(
                    f"{len(shown)} of {len(shown) + hidden} rows shown ({hidden} not shown); "
                    "--csv or --json prints them all, --max-rows N shows more",
                    style="dim",
                )
            else:
                out_console().print(f"{len(shown)} rows", style="dim")
