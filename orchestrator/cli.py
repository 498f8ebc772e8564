"""The `orch` command line: wiring only; each command lives in orchestrator/commands/."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as package_version

import typer

from orchestrator.commands.annotate import delete_command, note_command, tag_command
from orchestrator.commands.common import OrchCommand, OrchGroup
from orchestrator.commands.compare import compare_command
from orchestrator.commands.db import db_app
from orchestrator.commands.envs import envs_command
from orchestrator.commands.experiments import cancel_command, resume_command, submit_command
from orchestrator.commands.render import render_command
from orchestrator.commands.report import report_command
from orchestrator.commands.select import select_command
from orchestrator.commands.sql import sql_command
from orchestrator.commands.status import status_command
from orchestrator.commands.tune import tune_command

app = typer.Typer(
    name="orch",
    help=(
        "Train PPO and RARL-family agents on Ray, keep every snapshot, evaluate them on target envs.\n\n"
        "Results go to the project's orch.db: the nearest one in this directory or a parent (else this "
        "directory's, created by `orch submit`), or $ORCH_DB_URL / --db."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=OrchGroup,
)


def _version() -> str:
    try:
        return package_version("orch")
    except PackageNotFoundError:
        return "unknown"


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"orch {_version()}")
        raise typer.Exit()


@app.callback()
def _main(
    version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True, help="Print orch's version and exit."
    ),
) -> None:
    """The options of `orch` itself."""


for _name, _command in (
    ("submit", submit_command),
    ("status", status_command),
    ("resume", resume_command),
    ("cancel", cancel_command),
    ("sql", sql_command),
    ("report", report_command),
    ("render", render_command),
    ("compare", compare_command),
    ("tag", tag_command),
    ("note", note_command),
    ("delete", delete_command),
    ("select", select_command),
    ("tune", tune_command),
    ("envs", envs_command),
):
    app.command(_name, cls=OrchCommand)(_command)
app.add_typer(db_app, name="db")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
