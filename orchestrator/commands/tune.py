"""`orch tune TUNE.yaml [--wait] [--dry-run]`: an Optuna study whose trials are runs, chosen on a
validation task."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from orchestrator.commands.common import (
    WAIT_HELP,
    DbOption,
    StoreOption,
    out_console,
    print_json,
    settings_from,
    shows_errors,
)
from orchestrator.commands.tables import plural, print_table


@shows_errors
def tune_command(
    tune_file: Path = typer.Argument(..., help="Tune file (YAML).", show_default=False),
    wait: bool = typer.Option(False, "--wait", help=WAIT_HELP),
    dry_run: bool = typer.Option(
        False,
        "--dry-run",
        help="Check the tune file as `orch tune` does and show the study and its most cost; write nothing.",
    ),
    json_output: bool = typer.Option(False, "--json", help="Print the outcome as JSON."),
    train_cpus: int = typer.Option(1, "--train-cpus", min=1, help="CPUs per training job."),
    db: str | None = DbOption,
    store: str | None = StoreOption,
) -> None:
    """Record a study and start its scheduler: trials train as runs, every snapshot is evaluated on the
    validation targets with a few episodes, bad trials are pruned, and the chosen configuration's chosen
    snapshot (with its last and its source-best) goes to the held-out targets at the end."""
    from db.session import Database
    from orchestrator import actions
    from orchestrator.commands.experiments import start_scheduler
    from orchestrator.tune.status import study_result, study_summary
    from orchestrator.tune.tuner import record_tune

    spec = actions.tune_spec(tune_file)
    settings = settings_from(db, store)
    if dry_run:
        plan = actions.tune_plan(spec, settings)
        if json_output:
            print_json(plan)
        else:
            print_plan(out_console(), plan)
        return
    database = Database(settings.db_url)
    outcome = record_tune(database, spec)
    summary = study_summary(database, spec.name)
    if summary is None:  # record_tune has just written the study's row
        raise RuntimeError(f"study {spec.name} was not recorded")
    console = out_console()
    if json_output:
        print_json({"experiment": spec.name, "created": outcome.created, "study": summary.to_dict()})
    elif outcome.created:
        console.print(
            f"study [bold]{spec.name}[/]: {spec.n_trials} trials, {spec.parallel} at once, over "
            f"{', '.join(p.name for p in spec.search)}; validation on {', '.join(spec.validation)}"
        )
    else:
        console.print(summary.line())
    if summary.finished:
        if not json_output:
            console.print(f"the study is finished; `orch status {spec.name}` shows its result")
        return
    from orchestrator.select.jobs import scheduler_alive

    if not outcome.created and scheduler_alive(database, spec.name):
        if not json_output:
            console.print(f"its scheduler is working on it; `orch status {spec.name}` shows its progress")
        return
    show = wait and not json_output
    try:
        start_scheduler(database, settings, spec.name, wait=wait, quiet=json_output, train_cpus=train_cpus)
    except typer.Exit:  # it ran here and did not finish the study: say where it stands
        if show:
            _show_result(console, study_result(database, spec.name))
        raise
    if show:
        _show_result(console, study_result(database, spec.name))


def _show_result(console: Console, result: Any) -> None:
    if result is not None:
        print_result(console, result)


def print_plan(console: Console, plan: dict[str, Any]) -> None:
    """`orch tune --dry-run`: the study's settings and its most cost, as aligned rows."""
    from orchestrator.commands.dry_run import core_time

    o, e, trial = plan["objective"], plan["evaluate"], plan["trial_at_most"]
    rows = [
        ["source", plan["source"]],
        ["trials", f"{plan['n_trials']:,} in all, {plan['parallel']:,} at once"],
    ]
    for i, (name, text) in enumerate(plan["search"].items()):
        rows.append(["search" if i == 0 else "", f"{name}: {text}"])
    rows += [
        ["sampler", _options(plan["sampler"])],
        ["pruner", _options(plan["pruner"])],
        [
            "objective",
            f"{o['metric']}"
            + (f" above {o['threshold']:g}" if o["threshold"] is not None else "")
            + f" on {', '.join(plan['validation'])} ({o['episodes']:,} episodes x {o['steps_per_seed']:,} "
            "steps per snapshot)",
        ],
        [
            "held out",
            f"{', '.join(plan['targets'])} ({e['episodes']:,} episodes x {e['steps_per_seed']:,} steps, "
            "the chosen snapshots only)",
        ],
        [
            "a trial",
            f"at most {plural(trial['iterations'], 'iteration')}, {trial['train_timesteps']:,} env steps, "
            f"{plural(trial['snapshots'], 'snapshot')}",
        ],
        ["training env steps", f"at most {plan['train_timesteps_at_most']:,}"],
        [
            "evaluation env steps",
            f"at most {plan['validation_timesteps_at_most'] + plan['heldout_timesteps_at_most']:,} "
            f"(validation {plan['validation_timesteps_at_most']:,}, held out "
            f"{plan['heldout_timesteps_at_most']:,})",
        ],
        ["training", f"{core_time(plan['train_core_hours'])} at {plan['train_steps_per_s']:,} steps/s"],
        ["evaluation", f"{core_time(plan['eval_core_hours'])} at {plan['eval_steps_per_s']:,} steps/s"],
        ["total", f"at most {core_time(plan['core_hours'])}"],
    ]
    print_table(
        console, ["", ""], rows, title=f"{plan['experiment']} (dry run: nothing was written)", header=False
    )
    for name, basis in (("training", plan["train_rate_basis"]), ("evaluation", plan["eval_rate_basis"])):
        console.print(f"{name} rate: {basis}", style="dim", markup=False, soft_wrap=False)  # at words
    if plan["exists"]:
        console.print(f"{plan['study_status']}; `orch tune` with this file continues it", markup=False)
    else:
        console.print(f"new study; it would be recorded in {plan['database']}", markup=False)


def _options(options: dict[str, Any]) -> str:
    """'tpe (seed 0, n_startup_trials default)'."""
    rest = [f"{k} {'default' if v is None else v}" for k, v in options.items() if k != "type"]
    return options["type"] + (f" ({', '.join(rest)})" if rest else "")


def print_result(console: Console, result: Any) -> None:
    """Where a study stands after `orch tune --wait`: its trials, the best trial and its parameters,
    and the chosen snapshot's held-out returns beside the chosen run's last and source-best."""
    from orchestrator.tune.spec import param_label

    s = result.summary
    console.print(
        f"study {s.name}: {'finished' if s.finished else 'not finished'}; {s.complete} complete, "
        f"{s.pruned} pruned, {s.failed} failed"
        + (f", {s.cancelled} cancelled" if s.cancelled else "")
        + (f", {s.running} running" if s.running else ""),
        markup=False,
    )
    if s.best_trial is None:
        console.print("no trial completed: nothing was chosen", markup=False)
        return
    params = ", ".join(f"{k}={param_label(v)}" for k, v in s.best_params.items())
    console.print(
        f"best trial: {s.best_trial} (run {result.chosen_run_id}), objective {s.best_value:.4g} on "
        f"{', '.join(result.validation)}" + ("" if s.finished else " (so far)"),
        markup=False,
    )
    console.print(f"its parameters: {params}", markup=False)
    chosen = result.chosen
    if chosen is None:
        console.print(
            f"chosen snapshot: iteration {s.best_iteration}; its held-out evaluations are not done yet",
            markup=False,
        )
        return
    mean = chosen.mean_over(result.targets)
    console.print(
        f"chosen snapshot: iteration {chosen.iteration} (snapshot {chosen.snapshot_id}); held-out return "
        + ("not done yet" if mean is None else f"{mean:,.1f}"),
        markup=False,
    )
    targets = list(result.targets)
    rows = [
        [
            x.label,
            str(x.iteration),
            *(f"{x.returns[t]:,.1f}" if t in x.returns else "–" for t in targets),
            *([] if len(targets) < 2 else [_mean(x.mean_over(result.targets))]),
        ]
        for x in result.snapshots
    ]
    columns = ["snapshot", "iteration", *targets, *([] if len(targets) < 2 else ["mean"])]
    print_table(console, columns, rows, title="held-out return", right=columns[1:])


def _mean(x: float | None) -> str:
    return "–" if x is None else f"{x:,.1f}"
