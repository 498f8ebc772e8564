"""`orch db`: the results database's schema (upgrade to this orch's revision) and its reader role."""

from __future__ import annotations

import typer

from orchestrator.commands.common import DbOption, out_console, settings_from, shows_errors

db_app = typer.Typer(help="The results database: schema upgrades and a read-only role.", no_args_is_help=True)


@db_app.command("upgrade")
@shows_errors
def upgrade_command(db: str | None = DbOption) -> None:
    """Bring the database's schema to this orch's revision (creates it if empty). Back it up first."""
    from db.session import Database

    settings = settings_from(db)
    database = Database(settings.db_url, create=False, check=False)
    try:
        before, after = database.upgrade()
    finally:
        database.dispose()
    if before == after:
        out_console().print(f"{settings.db_url}: already at schema revision {after}")
    else:
        out_console().print(f"{settings.db_url}: schema revision {before or '(empty)'} → {after}")


@db_app.command("grant-reader")
@shows_errors
def grant_reader_command(
    role: str = typer.Argument("orch_reader", help="The role's name."),
    password: str = typer.Option(..., prompt=True, hide_input=True, help="The role's password."),
    db: str | None = DbOption,
) -> None:
    """PostgreSQL: create a role that can only read this database; prints the URL for `orch sql --db`."""
    from db.readonly import grant_reader

    settings = settings_from(db)
    url = grant_reader(settings.db_url, role, password)
    out_console().print(url.replace(f":{password}@", ":***@"))
