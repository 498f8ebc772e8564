"""Transfer metrics of fine-tuning: a fine-tuned run's learning curve against a from-scratch one.

A curve is (x, y): x the snapshot iteration (or env steps, or training time), ascending; y the mean
evaluation return there. With Taylor and Stone's names:

- jump-start: the fine-tuned curve's first point minus the from-scratch curve's first point (the
  return at the first evaluated snapshot: what the start is worth before much training);
- time to threshold: the first x at which a curve reaches the threshold (None: it never does);
- asymptote: the mean of a curve's last k points (the return it ends at, smoothed over k snapshots).

Pure functions of numbers; the report's fine-tuning section applies them (`orchestrator.report`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

ASYMPTOTE_POINTS = 3
"""k: the snapshots an asymptote is the mean of"""


def _finite(xs: Sequence[float], ys: Sequence[float]) -> list[tuple[float, float]]:
    if len(xs) != len(ys):
        raise ValueError(f"a curve has as many x as y values ({len(xs)} != {len(ys)})")
    return [
        (float(x), float(y)) for x, y in zip(xs, ys, strict=True) if math.isfinite(x) and math.isfinite(y)
    ]


def jump_start(tuned: Sequence[float], scratch: Sequence[float]) -> float:
    """First return of the fine-tuned curve minus the from-scratch one's (nan if either is empty)."""
    if not len(tuned) or not len(scratch):
        return math.nan
    return float(tuned[0]) - float(scratch[0])


def time_to_threshold(xs: Sequence[float], ys: Sequence[float], threshold: float) -> float | None:
    """The first x whose return is at least `threshold`; None when the curve never gets there."""
    return next((x for x, y in _finite(xs, ys) if y >= threshold), None)


def asymptote(ys: Sequence[float], k: int = ASYMPTOTE_POINTS) -> float:
    """Mean of the last `k` finite returns (of all of them when there are fewer; nan for none)."""
    if k < 1:
        raise ValueError(f"k must be at least 1 (got {k})")
    finite = [float(y) for y in ys if math.isfinite(y)]
    tail = finite[-k:]
    return sum(tail) / len(tail) if tail else math.nan


@dataclass(frozen=True)
class TransferMetrics:
    jump_start: float
    tuned_time: float | None
    scratch_time: float | None
    tuned_asymptote: float
    scratch_asymptote: float

    @property
    def asymptote_gain(self) -> float:
        return self.tuned_asymptote - self.scratch_asymptote


def transfer_metrics(
    tuned: tuple[Sequence[float], Sequence[float]],
    scratch: tuple[Sequence[float], Sequence[float]],
    threshold: float | None,
    k: int = ASYMPTOTE_POINTS,
) -> TransferMetrics:
    """The three metrics of a fine-tuned curve (x, y) against a from-scratch one (threshold None:
    no times)."""
    (tx, ty), (sx, sy) = tuned, scratch
    t, s = _finite(tx, ty), _finite(sx, sy)
    return TransferMetrics(
        jump_start=jump_start([y for _, y in t], [y for _, y in s]),
        tuned_time=None if threshold is None else time_to_threshold(tx, ty, threshold),
        scratch_time=None if threshold is None else time_to_threshold(sx, sy, threshold),
        tuned_asymptote=asymptote([y for _, y in t], k),
        scratch_asymptote=asymptote([y for _, y in s], k),
    )
