"""Choosing a snapshot from the policy buffer on a surrogate validation task (thesis §3.1.1, §5.3.1).

Pure functions over numbers. A candidate set is K snapshots of one run, or the K iterations of one
configuration's curve averaged over its seeds; for each snapshot there is a validation return (a few
episodes on the validation targets), a source return and a target return (the full protocol on the
held-out targets). The rules a researcher can follow without the target:

- ``validation``: the snapshot best on the validation targets (the surrogate validation task);
- ``last``: the last snapshot (the trained policy as it is);
- ``source``: the snapshot best on the source env;

and one that needs the target, shown as the yardstick:

- ``oracle``: the snapshot best on the held-out target. Nobody can follow it; its return minus a rule's
  return is that rule's regret (0 for a rule that finds the oracle's snapshot).

Ties go to the earliest snapshot; snapshots with no value (nan) are never picked.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from orchestrator.analysis import Correlation, Numbers, rank_correlation, threshold_area

RULES = ("validation", "last", "source", "oracle")
ORACLE = "oracle"
BY = ("best", "threshold_area")


@dataclass(frozen=True)
class Pick:
    """The snapshot one rule picks and what it returns on the target."""

    rule: str
    iteration: int
    target_return: float
    """nan when the picked snapshot has no target evaluation"""
    regret: float
    """oracle's target return minus this pick's (>= 0); nan when either is unknown"""

    @property
    def oracle(self) -> bool:
        """True for the pick that needed the target's returns: a yardstick, not a rule one can follow."""
        return self.rule == ORACLE


@dataclass(frozen=True)
class SnapshotPicks:
    """Each rule's pick among one candidate set, and how well validation and source rank the target."""

    picks: dict[str, Pick]
    """by rule, in RULES order; a rule with nothing to pick from (all nan) is left out"""
    validation_vs_target: Correlation
    source_vs_target: Correlation


def _argmax(values: np.ndarray) -> int | None:
    """Index of the largest finite value, the first on ties; None if there is none."""
    finite = np.isfinite(values)
    if not finite.any():
        return None
    return int(np.argmax(np.where(finite, values, -np.inf)))


def pick_snapshots(
    iterations: Sequence[int] | np.ndarray,
    validation: Numbers,
    source: Numbers,
    target: Numbers,
) -> SnapshotPicks:
    """Every rule's pick among K snapshots.

    Shapes: iterations, validation, source and target are [K], aligned (entry k is snapshot k); they need
    not be sorted. nan marks a value that is not known (e.g. a snapshot not evaluated on validation).
    The correlations are Spearman's ρ over the snapshots that have both values.
    """
    it = np.asarray(iterations, dtype=np.int64)
    val = np.asarray(validation, dtype=np.float64)
    src = np.asarray(source, dtype=np.float64)
    tgt = np.asarray(target, dtype=np.float64)
    if not (len(it) == len(val) == len(src) == len(tgt)):
        raise ValueError(f"unaligned inputs: {len(it)}, {len(val)}, {len(src)}, {len(tgt)} snapshots")
    order = np.argsort(it, kind="stable")  # earliest first, so ties go to the earliest
    it, val, src, tgt = it[order], val[order], src[order], tgt[order]
    chosen = {
        "validation": _argmax(val),
        "last": len(it) - 1 if len(it) else None,
        "source": _argmax(src),
        "oracle": _argmax(tgt),
    }
    best = float(tgt[chosen["oracle"]]) if chosen["oracle"] is not None else math.nan
    picks: dict[str, Pick] = {}
    for rule in RULES:
        k = chosen[rule]
        if k is None:
            continue
        value = float(tgt[k])
        picks[rule] = Pick(rule=rule, iteration=int(it[k]), target_return=value, regret=best - value)
    return SnapshotPicks(
        picks=picks,
        validation_vs_target=rank_correlation(val, tgt),
        source_vs_target=rank_correlation(src, tgt),
    )


def validation_score(
    iterations: Sequence[int] | np.ndarray, validation: Numbers, by: str, threshold: float | None = None
) -> float:
    """A candidate set's (a configuration's) score on validation, for choosing among configurations.

    by="best": its best snapshot's validation return; by="threshold_area": the area of its validation
    curve above `threshold` (analysis.threshold_area), which rewards many good snapshots over one.
    Shapes: iterations and validation [K]. nan when no snapshot has a validation value.
    """
    val = np.asarray(validation, dtype=np.float64)
    if by == "best":
        k = _argmax(val)
        return math.nan if k is None else float(val[k])
    if by == "threshold_area":
        if threshold is None:
            raise ValueError("threshold_area needs a threshold")
        return threshold_area(np.asarray(iterations, dtype=np.float64), val, threshold)
    raise ValueError(f"by must be one of {', '.join(BY)} (got {by!r})")


def choose(scores: Sequence[float]) -> int | None:
    """Index of the best score (the first on ties), None if no score is finite. Shape: [C]."""
    return _argmax(np.asarray(scores, dtype=np.float64))


def mean_over_targets(values_by_target: Sequence[Sequence[float]]) -> np.ndarray:
    """[T, K] returns per target and snapshot -> [K] mean over the targets (nan if any target lacks it)."""
    stacked = np.asarray(values_by_target, dtype=np.float64)
    if stacked.ndim != 2 or stacked.shape[0] == 0:
        raise ValueError("expected returns of shape [targets, snapshots] with at least one target")
    return stacked.mean(axis=0)
