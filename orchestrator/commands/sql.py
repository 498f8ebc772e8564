"""`orch sql`: read-only SQL over the results database."""

from __future__ import annotations

import csv
import json
import sys

import typer

from orchestrator.commands.common import (
    DbOption,
    existing_database,
    fail,
    out_console,
    settings_from,
    shows_errors,
)
from orchestrator.commands.tables import plural, print_table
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
    existing_database(settings).dispose()  # exit 2 naming the URL when there is none; creates nothing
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
            console = out_console()
            numeric = [
                c
                for i, c in enumerate(columns)
                if shown and all(isinstance(r[i], (int, float)) for r in shown)
            ]
            print_table(console, columns, [[_cell(v) for v in r] for r in shown], right=numeric)
            if hidden:
                console.print(
                    f"{len(shown)} of {len(shown) + hidden} rows shown ({hidden} not shown); "
                    "--csv or --json prints them all, --max-rows N shows more",
                    style="dim",
                    markup=False,
                )
            else:
                console.print(plural(len(shown), "row"), style="dim", markup=False)


def _cell(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, bytes):
        return f"<{len(value):,} bytes>"
    return str(value)
