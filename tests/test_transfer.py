"""The transfer metrics of fine-tuning against hand-computed values."""

from __future__ import annotations

import math

import pytest

from orchestrator.transfer import asymptote, jump_start, time_to_threshold, transfer_metrics

TUNED = ([25.0, 50.0, 75.0, 100.0], [300.0, 420.0, 380.0, 500.0])
SCRATCH = ([25.0, 50.0, 75.0, 100.0], [40.0, 120.0, 260.0, 410.0])


def test_jump_start_is_the_first_points_difference() -> None:
    assert jump_start(TUNED[1], SCRATCH[1]) == 260.0
    assert math.isnan(jump_start([], SCRATCH[1]))


def test_time_to_threshold_is_the_first_x_that_reaches_it() -> None:
    assert time_to_threshold(*TUNED, 400.0) == 50.0
    assert time_to_threshold(*SCRATCH, 400.0) == 100.0
    assert time_to_threshold(*SCRATCH, 410.0) == 100.0  # reaching it is enough
    assert time_to_threshold(*SCRATCH, 411.0) is None
    assert time_to_threshold([1.0, 2.0], [math.nan, 5.0], 1.0) == 2.0  # a non-finite point never counts


def test_asymptote_is_the_mean_of_the_last_k() -> None:
    assert asymptote(TUNED[1], 3) == pytest.approx((420 + 380 + 500) / 3)
    assert asymptote(TUNED[1], 1) == 500.0
    assert asymptote([7.0, 9.0], 5) == 8.0
    assert math.isnan(asymptote([], 3))
    with pytest.raises(ValueError):
        asymptote([1.0], 0)


def test_transfer_metrics_together() -> None:
    m = transfer_metrics(TUNED, SCRATCH, 400.0, k=2)
    assert (m.jump_start, m.tuned_time, m.scratch_time) == (260.0, 50.0, 100.0)
    assert (m.tuned_asymptote, m.scratch_asymptote) == (440.0, 335.0)
    assert m.asymptote_gain == 105.0
    assert transfer_metrics(TUNED, SCRATCH, None).tuned_time is None
