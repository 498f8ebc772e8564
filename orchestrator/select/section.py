"""The report's selection section: for an experiment with validation results (`orch select`'s), which
snapshot each rule picks per configuration and what it gets on the held-out targets.

`orch select` records its evaluations, not the question it was asked: the section asks it again of
every validation target and budget the experiment's validation results hold, one at a time, with the
experiment's other fully evaluated targets (its own, and those `orch select` held out) as the held-out
ones, the source env aside (the source-best rule is its). The numbers are `orch select`'s
(`build_selection`, `selection_rows`).
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select

from db.models import HELDOUT, PROTOCOL, VALIDATION, Evaluation, Run, Snapshot, TargetEnv
from db.queries import get_experiment
from db.session import Database
from orchestrator.grid.spec import Budget, EvaluateSpec
from orchestrator.select.jobs import Budgets, buffers
from orchestrator.select.numbers import RULE_TITLES, SelectionReport, build_selection, selection_rows

SELECTION_EXTRA = "selection"
"""Page.extras key of the section's `SelectionData`"""


@dataclass(frozen=True)
class ChosenOn:
    """The snapshots chosen on one validation target with one budget."""

    validation: str
    episodes: int
    report: SelectionReport


@dataclass(frozen=True)
class SelectionData:
    experiment: str
    choices: tuple[ChosenOn, ...]


def _validation_budgets(db: Database, experiment: str) -> list[tuple[str, Budget]]:
    """(validation target, budget) of each kind of validation evaluation the experiment has."""
    with db.session() as s:
        exp = get_experiment(s, experiment)
        rows = s.execute(
            select(TargetEnv.name, Evaluation.budget)
            .join(Evaluation, Evaluation.target_env_id == TargetEnv.id)
            .join(Snapshot, Snapshot.id == Evaluation.snapshot_id)
            .join(Run, Run.id == Snapshot.run_id)
            .where(Run.experiment_id == exp.id, Evaluation.purpose == VALIDATION)
            .distinct()
            .order_by(TargetEnv.name, Evaluation.budget)
        ).all()
    out = []
    for target, key in rows:
        budget = Budget.from_key(key, VALIDATION)
        if budget is not None:
            out.append((str(target), budget))
    return out


def _fully_evaluated(db: Database, experiment: str, heldout: Budget) -> list[str]:
    """The targets with evaluations at the experiment's full protocol: its own and those held out."""
    with db.session() as s:
        exp = get_experiment(s, experiment)
        rows = s.execute(
            select(TargetEnv.name, Evaluation.purpose, Evaluation.budget)
            .join(Evaluation, Evaluation.target_env_id == TargetEnv.id)
            .join(Snapshot, Snapshot.id == Evaluation.snapshot_id)
            .join(Run, Run.id == Snapshot.run_id)
            .where(Run.experiment_id == exp.id, Evaluation.purpose.in_((PROTOCOL, HELDOUT)))
            .distinct()
            .order_by(TargetEnv.id)
        ).all()
    names = [str(t) for t, purpose, key in rows if purpose == PROTOCOL or key == heldout.key]
    return list(dict.fromkeys(names))


def selection_data(db: Database, experiment: str) -> SelectionData | None:
    """Every choice on validation the experiment's results allow; None without validation results."""
    asked = _validation_budgets(db, experiment)
    if not asked:  # most experiments: nothing more to read
        return None
    with db.session() as s:
        exp = get_experiment(s, experiment)
        evaluate, source = EvaluateSpec.from_json(exp.evaluate_json), exp.source
    choices = []
    for validation, budget in asked:
        budgets = Budgets.of(evaluate.protocol, budget.episodes)
        if budget != budgets.validation:
            continue  # not `orch select`'s: it validates with the protocol's steps and actions
        evaluated = _fully_evaluated(db, experiment, budgets.heldout)
        targets = [t for t in evaluated if t not in (validation, source)]
        if not targets:
            continue
        full, val = buffers(db, experiment, (validation,), targets, budgets)
        report = build_selection(full, val, (validation,), targets, threshold=evaluate.threshold)
        choices.append(ChosenOn(validation, budget.episodes, report))
    return SelectionData(experiment, tuple(choices)) if choices else None


def _table(report: SelectionReport) -> str:
    head = "".join(
        f"<th>{html.escape(c)}</th>" for c in ("configuration", "target", *RULE_TITLES.values(), "ρ")
    )
    body = "".join(
        "<tr>"
        + "".join(
            f"<td>{html.escape(cell)}</td>" if i < 2 else f"<td class='num'>{html.escape(cell)}</td>"
            for i, cell in enumerate(row)
        )
        + "</tr>"
        for row in selection_rows(report)
    )
    return f"<table class='results'><tr>{head}</tr>{body}</table>"


def _correlations(report: SelectionReport) -> str:
    parts = []
    for target, c in report.correlation.items():
        rho = "–" if not math.isfinite(c.rho) else f"{c.rho:+.2f}"
        parts.append(f"{html.escape(target)}: ρ = {rho} over {c.n} snapshots")
    return "; ".join(parts)


def _section(page: Any) -> str | None:
    from orchestrator.report.page import heading

    data = page.extras.get(SELECTION_EXTRA)
    if not isinstance(data, SelectionData):
        return None
    parts = [
        heading("selection", "Snapshots chosen on a validation task"),
        "<p>From the experiment's validation results (<code>orch select</code>): per configuration (its "
        "curve averaged over seeds), the snapshot each rule picks and its return on each held-out target, "
        "as iteration: return (regret, the oracle's return minus the pick's). Validation-best picks on the "
        "validation target, last is the trained policy, source-best picks on the source, and the oracle "
        "picks on the held-out target itself (the yardstick). Held out: every other target the "
        "experiment evaluates with its full protocol, the source env aside.</p>",
    ]
    for choice in data.choices:
        r = choice.report
        parts += [
            f"<h3>Chosen on {html.escape(choice.validation)} ({choice.episodes} episode"
            f"{'' if choice.episodes == 1 else 's'} per snapshot)</h3>",
            _table(r),
            f"<p class='dim'>Source-best by {html.escape(r.source_from.replace('_', ' '))}. Rank correlation "
            f"of validation and held-out return over all snapshots: {_correlations(r)}.</p>",
        ]
        if r.chosen_configuration is not None:
            parts.append(
                f"<p>Configuration chosen on validation: <b>{html.escape(r.chosen_configuration)}</b>.</p>"
            )
    return "".join(parts)


def with_selection(
    db: Database, experiments: list[str], sections: Any, extras: dict[str, object] | None
) -> tuple[Any, dict[str, object] | None]:
    """The report's sections and extras with the selection section added when the (one) experiment
    has validation results; unchanged otherwise."""
    if len(experiments) != 1:
        return sections, extras
    data = selection_data(db, experiments[0])
    if data is None:
        return sections, extras
    from orchestrator.report.page import DEFAULT_SECTIONS, Section, add_section

    section = Section("selection", "selection", _section)
    return add_section(sections or DEFAULT_SECTIONS, section), {**(extras or {}), SELECTION_EXTRA: data}
