"""`orch compare EXP1 EXP2 ...`: configurations, how their configs differ, group results side by side."""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import typer

from orchestrator.commands.common import (
    DbOption,
    existing_database,
    naming_experiment,
    out_console,
    print_json,
    settings_from,
    shows_errors,
)
from orchestrator.commands.tables import plural, print_table, print_text
from orchestrator.errors import BadInputError
from workers.config import with_added_defaults

ALL_TARGETS = "all targets"
SHARED_TARGETS = "shared targets"
"""the overall group of experiments whose targets differ: the targets every one of them evaluates"""


@dataclass(frozen=True)
class GroupResult:
    targets: int
    best: float
    best_iteration: int
    last: float
    last_iteration: int


@dataclass
class ConfigurationRow:
    experiment: str
    label: str
    seeds: list[int]
    config: dict[str, Any]
    run_ids: list[int]
    groups: dict[str, GroupResult] = field(default_factory=dict)


def compare(results: list[Any]) -> tuple[list[str], list[ConfigurationRow], list[str]]:
    """(keys whose values differ between configurations, one row per configuration, group names).

    A group's result for a configuration: at each iteration the mean over the group's targets of the
    mean over seeds of each snapshot's mean return; `best` is its maximum, `last` its last iteration.
    The first group is over every target ("all targets") when the experiments evaluate the same ones;
    when they differ, over the targets they all evaluate ("shared targets"), so that no experiment's
    mean over its own targets stands beside another's over others.
    """
    from orchestrator.grid.labels import configuration_key, configuration_labels

    rows: list[ConfigurationRow] = []
    for res in results:
        by_config: dict[str, list[Any]] = {}
        for run in res.runs:
            by_config.setdefault(configuration_key(run.config), []).append(run)
        rows.extend(
            ConfigurationRow(
                res.name,
                "",
                sorted(r.seed for r in runs),
                with_added_defaults(runs[0].config),
                [r.id for r in runs],
            )
            for runs in by_config.values()
        )
    configs = [r.config for r in rows]
    keys = sorted({k for c in configs for k in c} - {"seed"})
    differing = [k for k in keys if len({json.dumps(c.get(k), default=str) for c in configs}) > 1]
    for row, label in zip(rows, configuration_labels(configs), strict=True):
        row.label = label

    overall, shared = overall_group(results)
    group_names: list[str] = [overall]
    for res in results:
        groups = {overall: tuple(res.targets) if overall == ALL_TARGETS else shared, **res.groups}
        group_names.extend(g for g in res.groups if g not in group_names)
        curve: dict[tuple[int, str], dict[int, float]] = defaultdict(dict)
        """(run, target) -> iteration -> the snapshot's mean return"""
        for e in res.evaluations:
            curve[(e.run_id, e.target)][e.iteration] = e.mean_return
        for row in rows:
            if row.experiment != res.name:
                continue
            for gname, members in groups.items():
                result = _group_result(curve, row.run_ids, members)
                if result is not None:
                    row.groups[gname] = result
    return differing, rows, group_names


def overall_group(results: list[Any]) -> tuple[str, tuple[str, ...]]:
    """("all targets", ()) when every experiment evaluates the same targets, else ("shared targets",
    the targets all of them evaluate, in the first experiment's order)."""
    if all(set(r.targets) == set(results[0].targets) for r in results):
        return ALL_TARGETS, ()
    shared = tuple(t for t in results[0].targets if all(t in r.targets for r in results))
    return SHARED_TARGETS, shared


def _group_result(
    curve: dict[tuple[int, str], dict[int, float]], run_ids: list[int], targets: tuple[str, ...]
) -> GroupResult | None:
    per_target: dict[str, dict[int, float]] = {}
    for t in targets:
        by_iteration: dict[int, list[float]] = defaultdict(list)
        for run in run_ids:
            for it, y in curve.get((run, t), {}).items():
                by_iteration[it].append(y)
        if by_iteration:
            per_target[t] = {it: sum(ys) / len(ys) for it, ys in by_iteration.items()}
    if not per_target:
        return None
    common = sorted(set.intersection(*(set(c) for c in per_target.values())))
    if not common:
        return None
    series = {it: sum(c[it] for c in per_target.values()) / len(per_target) for it in common}
    best_it = max(series, key=lambda it: (series[it], -it))
    return GroupResult(len(per_target), series[best_it], best_it, series[common[-1]], common[-1])


def _value(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


@shows_errors
def compare_command(
    experiments: list[str] = typer.Argument(
        ..., help="Two or more experiments (one shows its configurations)."
    ),
    json_output: bool = typer.Option(False, "--json", help="Print one JSON document instead."),
    db: str | None = DbOption,
) -> None:
    """Configurations of experiments, their config differences, and target-group results side by side."""
    from db.results import experiment_results

    if len(set(experiments)) != len(experiments):
        raise BadInputError("an experiment is named twice", hint="name each experiment once")
    settings = settings_from(db)
    database = existing_database(settings)
    results = []
    try:
        for name in experiments:
            with naming_experiment(database, settings, name), database.session() as s:
                results.append(experiment_results(s, name))
    finally:
        database.dispose()
    differing, rows, groups = compare(results)
    if json_output:
        print_json(
            {
                "experiments": experiments,
                "differing_keys": differing,
                "groups": groups,
                "configurations": [
                    {
                        "experiment": r.experiment,
                        "configuration": r.label,
                        "seeds": r.seeds,
                        "differing": {k: r.config.get(k) for k in differing},
                        "results": {
                            g: {
                                "targets": x.targets,
                                "best": x.best,
                                "best_iteration": x.best_iteration,
                                "last": x.last,
                                "last_iteration": x.last_iteration,
                            }
                            for g, x in r.groups.items()
                        },
                    }
                    for r in rows
                ],
            }
        )
        return
    console = out_console()
    print_table(
        console,
        ["experiment", "configuration", "seeds", *differing],
        [
            [
                r.experiment,
                r.label,
                ", ".join(map(str, r.seeds)),
                *(_value(r.config.get(k)) for k in differing),
            ]
            for r in rows
        ],
        title=f"{plural(len(rows), 'configuration')}; the keys that differ between them",
    )
    print_table(
        console,
        ["experiment", "configuration", *groups],
        [
            [
                r.experiment,
                r.label,
                *(
                    f"{x.best:,.1f} @{x.best_iteration} (last {x.last:,.1f})"
                    if (x := r.groups.get(g))
                    else "-"
                    for g in groups
                ),
            ]
            for r in rows
        ],
        title="mean return over each group's targets: best @iteration (last iteration's)",
    )
    overall, shared = overall_group(results)
    if overall == SHARED_TARGETS:
        over = (
            f"the {plural(len(shared), 'target')} they all evaluate ({', '.join(shared)})"
            if shared
            else "the targets they all evaluate, and there are none"
        )
        others = "; ".join(
            f"{r.name} also evaluates {', '.join(t for t in r.targets if t not in shared)}"
            for r in results
            if any(t not in shared for t in r.targets)
        )
        print_text(
            console,
            f"the experiments evaluate different targets: {SHARED_TARGETS} is the mean over {over}; {others}",
        )
