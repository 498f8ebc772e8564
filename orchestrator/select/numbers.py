"""`orch select`'s numbers: from a buffer's returns to per-configuration picks, regrets, correlations.

Per run, the candidates are the run's snapshots; per configuration (runs that differ only by seed), the
iterations of its curve averaged over seeds. The target return of a candidate set is given per held-out
target and, with several, as their mean ("mean" row): the grouped comparison of §5.3.1.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from db.selection import SelectionBuffer, SnapshotReturns
from orchestrator.analysis import Correlation, rank_correlation
from orchestrator.grid.labels import configuration_key, configuration_labels
from orchestrator.select.rules import RULES, SnapshotPicks, choose, pick_snapshots, validation_score

MEAN = "mean"
"""the row of the mean over the held-out targets"""


@dataclass(frozen=True)
class SnapshotValues:
    """Shapes: [K] each, the snapshots of one run or one configuration's iterations."""

    iterations: np.ndarray
    validation: np.ndarray
    source: np.ndarray
    targets: dict[str, np.ndarray]


@dataclass(frozen=True)
class CandidateRow:
    """One candidate set (a configuration or a run) on one held-out target (or their mean)."""

    label: str
    run_ids: tuple[int, ...]
    target: str
    picks: SnapshotPicks
    validation_score: float


@dataclass(frozen=True)
class SelectionReport:
    experiment: str
    validation: tuple[str, ...]
    targets: tuple[str, ...]
    by: str
    source_from: str
    """"evaluation" (the full protocol on the source env) or "train_return" (the training episodes)"""
    configurations: tuple[CandidateRow, ...]
    runs: tuple[CandidateRow, ...]
    correlation: dict[str, Correlation]
    """over all snapshots: validation return vs each target's return (and the mean's)"""
    chosen_configuration: str | None
    """the configuration with the best validation score (`by`)"""

    def to_dict(self) -> dict[str, object]:
        def row(r: CandidateRow) -> dict[str, object]:
            return {
                "label": r.label,
                "run_ids": list(r.run_ids),
                "target": r.target,
                "validation_score": _num(r.validation_score),
                "picks": {
                    rule: {
                        "iteration": p.iteration,
                        "target_return": _num(p.target_return),
                        "regret": _num(p.regret),
                        "oracle": p.oracle,
                    }
                    for rule, p in r.picks.picks.items()
                },
                "validation_vs_target_rho": _num(r.picks.validation_vs_target.rho),
                "source_vs_target_rho": _num(r.picks.source_vs_target.rho),
            }

        return {
            "experiment": self.experiment,
            "validation": list(self.validation),
            "targets": list(self.targets),
            "by": self.by,
            "source_from": self.source_from,
            "chosen_configuration": self.chosen_configuration,
            "configurations": [row(r) for r in self.configurations],
            "runs": [row(r) for r in self.runs],
            "correlation": {
                t: {"rho": _num(c.rho), "pvalue": _num(c.pvalue), "n": c.n}
                for t, c in self.correlation.items()
            },
        }


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _mean_of(returns: dict[str, float], names: Sequence[str]) -> float:
    """Mean over `names` of a snapshot's returns; nan if any of them is missing."""
    if not names or any(n not in returns for n in names):
        return math.nan
    return float(np.mean([returns[n] for n in names]))


def _values(
    snaps: Sequence[SnapshotReturns],
    validation_of: dict[int, dict[str, float]],
    validation: Sequence[str],
    targets: Sequence[str],
    source_of: dict[int, float],
) -> SnapshotValues:
    order = sorted(snaps, key=lambda s: s.iteration)
    per_target = {t: np.array([s.returns.get(t, math.nan) for s in order]) for t in targets}
    if len(targets) > 1:
        per_target[MEAN] = np.array([_mean_of(s.returns, targets) for s in order])
    return SnapshotValues(
        iterations=np.array([s.iteration for s in order], dtype=np.int64),
        validation=np.array([_mean_of(validation_of.get(s.snapshot_id, {}), validation) for s in order]),
        source=np.array([source_of.get(s.snapshot_id, math.nan) for s in order]),
        targets=per_target,
    )


def _over_seeds(per_run: Sequence[SnapshotValues]) -> SnapshotValues:
    """A configuration's curves: at each iteration any run has, the mean over the runs with a value."""
    iterations = np.unique(np.concatenate([v.iterations for v in per_run])) if per_run else np.zeros(0, int)

    def mean(field: str, target: str | None = None) -> np.ndarray:
        stacked = np.full((len(per_run), len(iterations)), np.nan)
        for i, v in enumerate(per_run):
            values = getattr(v, field) if target is None else v.targets[target]
            stacked[i, np.searchsorted(iterations, v.iterations)] = values
        finite = np.isfinite(stacked)
        n = finite.sum(axis=0)
        total = np.where(finite, stacked, 0.0).sum(axis=0)
        return np.where(n > 0, total / np.maximum(n, 1), np.nan)

    targets = list(per_run[0].targets) if per_run else []
    return SnapshotValues(
        iterations=iterations,
        validation=mean("validation"),
        source=mean("source"),
        targets={t: mean("targets", t) for t in targets},
    )


def build_selection(
    buffer: SelectionBuffer,
    validation_buffer: SelectionBuffer,
    validation: Sequence[str],
    targets: Sequence[str],
    *,
    by: str = "best",
    threshold: float | None = None,
) -> SelectionReport:
    """Every rule's picks per configuration and per run.

    `buffer` holds the full-protocol returns on `targets` (and on the source env where the experiment
    evaluates it); `validation_buffer` the validation returns on `validation`.
    """
    validation_of = {s.snapshot_id: s.returns for s in validation_buffer.snapshots}
    on_source = all(buffer.source in s.returns for s in buffer.snapshots) and bool(buffer.snapshots)
    source_of = {
        s.snapshot_id: (
            s.returns[buffer.source]
            if on_source
            else (math.nan if s.train_return is None else float(s.train_return))
        )
        for s in buffer.snapshots
    }
    snaps_by_run: dict[int, list[SnapshotReturns]] = {}
    for s in buffer.snapshots:
        snaps_by_run.setdefault(s.run_id, []).append(s)
    runs = [r for r in buffer.runs if r.id in snaps_by_run]
    run_values = {
        r.id: _values(snaps_by_run[r.id], validation_of, validation, targets, source_of) for r in runs
    }

    groups: dict[str, list[int]] = {}
    for r in runs:
        groups.setdefault(configuration_key(r.config), []).append(r.id)
    config_of = {r.id: r.config for r in runs}
    labels = configuration_labels([config_of[ids[0]] for ids in groups.values()]) if groups else []
    seed_of = {r.id: r.seed for r in runs}

    shown = [*targets, *([MEAN] if len(targets) > 1 else [])]
    config_rows: list[CandidateRow] = []
    run_rows: list[CandidateRow] = []
    scores: list[float] = []
    for label, ids in zip(labels, groups.values(), strict=True):
        values = _over_seeds([run_values[i] for i in ids])
        score = validation_score(values.iterations, values.validation, by, threshold)
        scores.append(score)
        for t in shown:
            picks = pick_snapshots(values.iterations, values.validation, values.source, values.targets[t])
            config_rows.append(CandidateRow(label, tuple(ids), t, picks, score))
        for i in ids:
            v = run_values[i]
            run_score = validation_score(v.iterations, v.validation, by, threshold)
            for t in shown:
                picks = pick_snapshots(v.iterations, v.validation, v.source, v.targets[t])
                run_rows.append(CandidateRow(f"{label} seed={seed_of[i]}", (i,), t, picks, run_score))

    every = list(run_values.values())
    correlation = {
        t: rank_correlation(
            np.concatenate([v.validation for v in every]) if every else [],
            np.concatenate([v.targets[t] for v in every]) if every else [],
        )
        for t in shown
    }
    best = choose(scores)
    return SelectionReport(
        experiment=buffer.experiment,
        validation=tuple(validation),
        targets=tuple(targets),
        by=by,
        source_from="evaluation" if on_source else "train_return",
        configurations=tuple(config_rows),
        runs=tuple(run_rows),
        correlation=correlation,
        chosen_configuration=None if best is None else labels[best],
    )


RULE_TITLES = {
    "validation": "validation-best",
    "last": "last",
    "source": "source-best",
    "oracle": "oracle",
}
"""each rule's column, as `orch select` and the report's selection section show them"""


def _shown(x: float | None) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.0f}"


def selection_rows(report: SelectionReport) -> list[list[str]]:
    """One row per configuration and held-out target: its label, the target, each rule's pick as
    'iteration: return (regret)' (the oracle's without a regret), and ρ of validation and target."""
    rows = []
    for row in report.configurations:
        cells = [row.label, row.target]
        for rule in RULE_TITLES:
            p = row.picks.picks.get(rule)
            if p is None:
                cells.append("–")
            elif rule == "oracle":
                cells.append(f"{p.iteration}: {_shown(p.target_return)}")
            else:
                cells.append(f"{p.iteration}: {_shown(p.target_return)} ({_shown(p.regret)})")
        rho = row.picks.validation_vs_target.rho
        cells.append("–" if not math.isfinite(rho) else f"{rho:+.2f}")
        rows.append(cells)
    return rows


__all__ = [
    "MEAN",
    "RULES",
    "RULE_TITLES",
    "CandidateRow",
    "SelectionReport",
    "build_selection",
    "selection_rows",
]
