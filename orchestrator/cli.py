"""The `orch` command line: wiring only; each command lives in orchestrator/commands/."""

from __future__ import annotations

import typer

from orchestrator.commands.envs import envs_command
from orchestrator.commands.experiments import cancel_command, resume_command, status_command, submit_command
from orchestrator.commands.render import render_command
from orchestrator.commands.report import report_command
from orchestrator.commands.sql import sql_command

app = typer.Typer(
    name="orch",
    help="Train PPO and RARL-family agents on Ray, keep every snapshot, evaluate them on target envs.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.command("submit")(submit_command)
app.command("status")(status_command)
app.command("resume")(resume_command)
app.command("cancel")(cancel_command)
app.command("sql")(sql_command)
app.command("report")(report_command)
app.command("render")(render_command)
app.command("envs")(envs_command)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
