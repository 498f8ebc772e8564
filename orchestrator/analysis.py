"""Pure metrics over a policy buffer's evaluations (thesis §5.3): curves, threshold area, groups, best
snapshots, IQM with stratified-bootstrap intervals, and the source/target rank correlation.

Everything here takes numbers and returns numbers: no database, no Plotly. Standard deviations are
population ones (ddof=0), as the evaluation's own `std_return` is.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# Keys that only the RARL family uses: a PPO run carries their defaults, so they never label a PPO config.

Numbers = Sequence[float] | np.ndarray
"""a sequence of numbers: a list, or a 1-D numpy array"""


def _stats() -> Any:
    """scipy.stats, imported when a statistic is first computed (it takes about a second to import,
    which a command that computes none should not pay)."""
    import scipy.stats

    return scipy.stats


IQM_TRIM = 0.25
"""IQM: the mean of the middle 50%, i.e. trimmed by 25% at each end (scipy.stats.trim_mean, as rliable)"""


# ---------------------------------------------------------------------------------------------- curves


@dataclass(frozen=True, eq=False)
class RunEvaluations:
    """One run's evaluations on one target, by snapshot iteration. All arrays have shape [K]."""

    iterations: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    """population std over the evaluation's episodes"""
    episodes: np.ndarray

    @classmethod
    def of(
        cls,
        iterations: Sequence[int],
        mean: Sequence[float],
        std: Sequence[float] | None = None,
        episodes: Sequence[int] | None = None,
    ) -> RunEvaluations:
        k = len(iterations)
        order = np.argsort(np.asarray(iterations), kind="stable")
        return cls(
            iterations=np.asarray(iterations, dtype=np.int64)[order],
            mean=np.asarray(mean, dtype=np.float64)[order],
            std=np.zeros(k) if std is None else np.asarray(std, dtype=np.float64)[order],
            episodes=np.ones(k, dtype=np.int64) if episodes is None else np.asarray(episodes)[order],
        )


@dataclass(frozen=True, eq=False)
class Curve:
    """Return over snapshot iteration: at each iteration a mean, a std, and how many values (n) made them.

    Shapes: [K] each, iterations ascending.
    """

    iterations: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    n: np.ndarray

    def __len__(self) -> int:
        return len(self.iterations)

    @classmethod
    def of_run(cls, run: RunEvaluations) -> Curve:
        """A single run's curve: its mean return, and the std over its episodes."""
        return cls(run.iterations, run.mean, run.std, run.episodes)


def _aligned(runs: Sequence[RunEvaluations]) -> tuple[np.ndarray, np.ndarray]:
    """The union of the runs' iterations [K], and a mask [R, K] of which run has which iteration."""
    if not runs:
        return np.zeros(0, np.int64), np.zeros((0, 0), bool)
    iterations = np.unique(np.concatenate([r.iterations for r in runs]))
    has = np.zeros((len(runs), len(iterations)), bool)
    for i, r in enumerate(runs):
        has[i, np.searchsorted(iterations, r.iterations)] = True
    return iterations, has


def _spread(runs: Sequence[RunEvaluations], iterations: np.ndarray, field: str, fill: float) -> np.ndarray:
    """[R, K]: each run's `field` at each of `iterations`, `fill` where it has no snapshot."""
    out = np.full((len(runs), len(iterations)), fill, dtype=np.float64)
    for i, r in enumerate(runs):
        out[i, np.searchsorted(iterations, r.iterations)] = getattr(r, field)
    return out


def curve_over_seeds(runs: Sequence[RunEvaluations]) -> Curve:
    """Mean ± std across runs (seeds) of each run's mean return, at every iteration any run has.

    n is the number of seeds at that iteration (fewer while some runs are still training).
    """
    iterations, has = _aligned(runs)
    values = _spread(runs, iterations, "mean", 0.0)
    n = has.sum(axis=0)
    mean = (values * has).sum(axis=0) / np.maximum(n, 1)
    std = np.sqrt((np.square(values - mean) * has).sum(axis=0) / np.maximum(n, 1))
    return Curve(iterations, mean, std, n.astype(np.int64))


def pool(counts: np.ndarray, means: np.ndarray, stds: np.ndarray) -> tuple[int, float, float]:
    """(n, mean, population std) of the union of groups given by their sizes, means and population stds.

    Exact: E[x²] of a group is std² + mean², so the pooled variance is Σnᵢ(sᵢ² + mᵢ²)/N − M².
    """
    counts = np.asarray(counts, dtype=np.float64)
    total = counts.sum()
    mean = float((counts * means).sum() / total)
    second = float((counts * (np.square(stds) + np.square(means))).sum() / total)
    return int(total), mean, math.sqrt(max(second - mean * mean, 0.0))


def curve_over_episodes(runs: Sequence[RunEvaluations]) -> Curve:
    """Mean ± std over all episodes of all runs (seeds) at each iteration, as if one big evaluation.

    Computed from each evaluation's (episodes, mean, std) as `pool` does, which is exact for
    population stds.
    """
    iterations, _ = _aligned(runs)
    counts = _spread(runs, iterations, "episodes", 0.0)  # a missing snapshot weighs nothing
    means = _spread(runs, iterations, "mean", 0.0)
    stds = _spread(runs, iterations, "std", 0.0)
    total = counts.sum(axis=0)
    mean = (counts * means).sum(axis=0) / total
    second = (counts * (np.square(stds) + np.square(means))).sum(axis=0) / total
    std = np.sqrt(np.maximum(second - np.square(mean), 0.0))
    return Curve(iterations, mean, std, total.astype(np.int64))


def mean_over_targets(curves: Sequence[Curve]) -> Curve:
    """Grouped comparison (§5.3.1): at each iteration every curve has, the mean of the curves' means.

    std is the std across the targets, n the number of targets. Iterations missing on any target are
    left out, so a point never averages a different set of targets than its neighbours.
    """
    if not curves:
        return Curve(np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0, np.int64))
    common = curves[0].iterations
    for c in curves[1:]:
        common = np.intersect1d(common, c.iterations)
    stacked = np.stack([c.mean[np.searchsorted(c.iterations, common)] for c in curves])  # [targets, K]
    return Curve(
        common,
        stacked.mean(axis=0),
        stacked.std(axis=0),
        np.full(len(common), len(curves), dtype=np.int64),
    )


# ---------------------------------------------------------------------------------- threshold area


def threshold_area(iterations: Numbers, returns: Numbers, threshold: float) -> float:
    """Area between the curve and the threshold where the curve is above it, per iteration.

    The curve is the straight-line interpolation between snapshots (as plotted); the area is the
    exact integral of max(curve − threshold, 0): the trapezoid rule on the clipped curve after the
    points where a segment crosses the threshold are inserted. Dividing by the iteration span turns
    it into a return above the threshold averaged over training, so curves with different snapshot
    intervals (or lengths) compare. One snapshot: max(return − threshold, 0). No snapshot: nan.
    """
    x = np.asarray(iterations, dtype=np.float64)
    y = np.asarray(returns, dtype=np.float64) - threshold
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    order = np.argsort(x, kind="stable")
    x, y = x[order], y[order]
    if len(x) == 0:
        return math.nan
    span = x[-1] - x[0]
    if span == 0:
        return float(max(y.max(), 0.0))
    area = 0.0
    for x0, x1, a, b in zip(x[:-1], x[1:], y[:-1], y[1:], strict=True):
        h = x1 - x0
        if a >= 0 and b >= 0:
            area += h * (a + b) / 2
        elif a > 0 > b or b > 0 > a:  # crosses: only the triangle on the upper side counts
            top = max(a, b)
            area += h * top * top / (2 * abs(a - b))
    return float(area / span)


# ------------------------------------------------------------------------------ best snapshots


@dataclass(frozen=True)
class BestAndLast:
    """A curve's best snapshot (highest mean; the earliest on ties) and its last one.

    The last snapshot's target return is the jumpstart a researcher gets by taking the trained policy
    as it is; `gap` is what picking the best snapshot from the buffer adds to it.
    """

    best_iteration: int
    best_mean: float
    best_std: float
    last_iteration: int
    last_mean: float
    last_std: float

    @property
    def gap(self) -> float:
        return self.best_mean - self.last_mean


def best_and_last(curve: Curve) -> BestAndLast | None:
    if len(curve) == 0 or not np.isfinite(curve.mean).any():
        return None
    b = int(np.nanargmax(curve.mean))
    return BestAndLast(
        best_iteration=int(curve.iterations[b]),
        best_mean=float(curve.mean[b]),
        best_std=float(curve.std[b]),
        last_iteration=int(curve.iterations[-1]),
        last_mean=float(curve.mean[-1]),
        last_std=float(curve.std[-1]),
    )


def value_at(curve: Curve, iteration: int) -> tuple[float, float] | None:
    """(mean, std) of `curve` at `iteration`, or None if it has no such snapshot."""
    i = np.searchsorted(curve.iterations, iteration)
    if i < len(curve) and curve.iterations[i] == iteration:
        return float(curve.mean[i]), float(curve.std[i])
    return None


# ---------------------------------------------------------------------------- across seeds: IQM


@dataclass(frozen=True)
class Interval:
    """A point estimate and its confidence interval; low and high are nan when no interval exists."""

    point: float
    low: float
    high: float

    @property
    def has_interval(self) -> bool:
        return math.isfinite(self.low) and math.isfinite(self.high)


def iqm(values: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% of the values (rliable's aggregate_iqm)."""
    x = np.asarray(values, dtype=np.float64).ravel()
    return float(_stats().trim_mean(x, IQM_TRIM)) if x.size else math.nan


def iqm_interval(
    scores_by_task: Sequence[Sequence[float]],
    *,
    reps: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> Interval:
    """IQM of all scores, with a stratified-bootstrap percentile confidence interval (rliable's).

    `scores_by_task[m]` holds task m's scores, one per run (seed). rliable's StratifiedBootstrap
    resamples runs with replacement within each task, independently across tasks, and takes the
    percentile interval. scipy.stats.bootstrap does exactly that when each task is passed as its own
    sample (paired=False resamples every sample independently) with method="percentile". A task with
    a single run resamples to itself, so it enters as a constant (scipy refuses one-value samples).
    With no task having two runs there is nothing to resample: the interval is nan.
    """
    tasks = [np.asarray(t, dtype=np.float64) for t in scores_by_task]
    tasks = [t[np.isfinite(t)] for t in tasks]
    tasks = [t for t in tasks if t.size]
    if not tasks:
        return Interval(math.nan, math.nan, math.nan)
    point = iqm(np.concatenate(tasks))
    varying = [t for t in tasks if t.size >= 2]
    fixed = np.concatenate([t for t in tasks if t.size < 2] or [np.zeros(0)])
    if not varying:
        return Interval(point, math.nan, math.nan)

    def statistic(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
        batch = samples[0].shape[:-1]
        constant = np.broadcast_to(fixed, (*batch, fixed.size))
        return _stats().trim_mean(np.concatenate([*samples, constant], axis=-1), IQM_TRIM, axis=-1)

    with warnings.catch_warnings():
        # identical resamples (e.g. equal scores) make a degenerate distribution: a zero-width interval
        warnings.simplefilter("ignore", _stats().DegenerateDataWarning)
        result = _stats().bootstrap(
            varying,
            statistic,
            n_resamples=reps,
            paired=False,
            vectorized=True,
            confidence_level=confidence,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
    return Interval(point, float(result.confidence_interval.low), float(result.confidence_interval.high))


@dataclass(frozen=True)
class PermutationTest:
    """Two-sided permutation test of a difference between two groups of runs.

    `difference` is statistic(a) - statistic(b); `pvalue` the share of relabellings whose |difference|
    is at least the observed one (the observed labelling included, so it is never 0); `exact` says
    whether every relabelling was enumerated or `permutations` random ones were drawn.
    """

    difference: float
    pvalue: float
    permutations: int
    exact: bool


def permutation_test(
    a: Sequence[float],
    b: Sequence[float],
    *,
    statistic: str = "mean",
    max_exact: int = 200_000,
    reps: int = 100_000,
    seed: int = 0,
) -> PermutationTest:
    """Is group a's `statistic` ("mean" or "iqm") different from group b's beyond relabelling chance?

    Under the null the runs are exchangeable, so every split of the pooled values into groups of
    len(a) and len(b) is equally likely. With at most `max_exact` splits (8 against 8: 12,870) all are
    enumerated and the p-value is exact; otherwise `reps` random splits are drawn and the p-value is
    (hits + 1) / (reps + 1). Shapes: a [n], b [m], both n, m >= 1 after dropping non-finite values.
    """
    if statistic not in ("mean", "iqm"):
        raise ValueError(f"statistic must be 'mean' or 'iqm', not {statistic!r}")
    x = np.asarray(a, dtype=np.float64)
    y = np.asarray(b, dtype=np.float64)
    x, y = x[np.isfinite(x)], y[np.isfinite(y)]
    if not x.size or not y.size:
        return PermutationTest(math.nan, math.nan, 0, True)
    pooled = np.concatenate([x, y])
    n = x.size

    def stat(groups: np.ndarray) -> np.ndarray:
        if statistic == "mean":
            return groups.mean(axis=-1)
        return _stats().trim_mean(groups, IQM_TRIM, axis=-1)

    observed = float(stat(x) - stat(y))
    total = math.comb(pooled.size, n)
    if total <= max_exact:
        chosen = np.array(list(itertools.combinations(range(pooled.size), n)), dtype=np.int64)
        exact = True
    else:
        rng = np.random.default_rng(seed)
        chosen = np.argsort(rng.random((reps, pooled.size)), axis=1)[:, :n]
        exact = False
    in_a = np.zeros((len(chosen), pooled.size), dtype=bool)
    np.put_along_axis(in_a, chosen, True, axis=1)
    order = np.argsort(~in_a, axis=1, kind="stable")  # each row: a's members first, then b's
    relabelled = pooled[order]
    differences = stat(relabelled[:, :n]) - stat(relabelled[:, n:])
    # a relative tolerance, so that a split equal to the observed one in exact arithmetic counts
    hits = int(np.sum(np.abs(differences) >= abs(observed) * (1 - 1e-12) - 1e-12))
    pvalue = hits / len(chosen) if exact else (hits + 1) / (len(chosen) + 1)
    return PermutationTest(observed, pvalue, len(chosen), exact)


# -------------------------------------------------------------------------- rank correlation


@dataclass(frozen=True)
class Correlation:
    """Spearman's rank correlation over n paired values; rho is nan with fewer than 3 or constant ones."""

    rho: float
    pvalue: float
    n: int


def rank_correlation(source: Numbers, target: Numbers) -> Correlation:
    """Does a snapshot's source return rank it on the target? Spearman's ρ over the pairs (§5.3)."""
    x = np.asarray(source, dtype=np.float64)
    y = np.asarray(target, dtype=np.float64)
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    n = int(x.size)
    if n < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return Correlation(math.nan, math.nan, n)
    result = _stats().spearmanr(x, y)
    return Correlation(float(result.statistic), float(result.pvalue), n)
