from __future__ import annotations

import math

import numpy as np
import pytest

from orchestrator.select.rules import choose, mean_over_targets, pick_snapshots, validation_score

# A buffer whose returns are known: five snapshots. The source return climbs, the target return peaks
# early (the thesis's concave target curve) and validation, nearer the target, peaks one snapshot later.
ITERATIONS = [10, 20, 30, 40, 50]
SOURCE = [100.0, 400.0, 900.0, 1500.0, 2000.0]
TARGET = [300.0, 1200.0, 900.0, 500.0, 200.0]
VALIDATION = [200.0, 800.0, 1000.0, 600.0, 300.0]


def test_each_rule_picks_the_known_snapshot_with_the_known_regret() -> None:
    result = pick_snapshots(ITERATIONS, VALIDATION, SOURCE, TARGET)
    got = {rule: (p.iteration, p.target_return, p.regret) for rule, p in result.picks.items()}
    assert got == {
        "validation": (30, 900.0, 300.0),
        "last": (50, 200.0, 1000.0),
        "source": (50, 200.0, 1000.0),
        "oracle": (20, 1200.0, 0.0),
    }
    assert [p.oracle for p in result.picks.values()] == [False, False, False, True]


def test_the_rank_correlations_over_snapshots() -> None:
    result = pick_snapshots(ITERATIONS, VALIDATION, SOURCE, TARGET)
    # validation ranks 1 4 5 3 2, target ranks 2 5 4 3 1: rho = 1 - 6 * 4 / 120 = 0.8
    assert result.validation_vs_target.rho == pytest.approx(0.8)
    assert result.validation_vs_target.n == 5
    # source ranks 1 2 3 4 5 against 2 5 4 3 1: rho = 1 - 6 * 28 / 120 = -0.4
    assert result.source_vs_target.rho == pytest.approx(-0.4)


def test_order_of_the_input_does_not_matter_and_ties_go_to_the_earliest() -> None:
    perm = [3, 0, 4, 1, 2]
    shuffled = [[xs[i] for i in perm] for xs in (ITERATIONS, VALIDATION, SOURCE, TARGET)]
    assert pick_snapshots(*shuffled).picks == pick_snapshots(ITERATIONS, VALIDATION, SOURCE, TARGET).picks
    tied = pick_snapshots([1, 2, 3], [5.0, 7.0, 7.0], [1.0, 1.0, 1.0], [3.0, 2.0, 3.0])
    assert tied.picks["validation"].iteration == 2
    assert tied.picks["source"].iteration == 1
    assert tied.picks["oracle"].iteration == 1
    assert tied.picks["validation"].regret == 1.0


def test_snapshots_without_a_value_are_never_picked() -> None:
    validation = [math.nan, 800.0, math.nan, 900.0, math.nan]  # only two snapshots were validated
    result = pick_snapshots(ITERATIONS, validation, SOURCE, TARGET)
    assert result.picks["validation"].iteration == 40
    assert result.picks["validation"].regret == 700.0
    assert result.validation_vs_target.n == 2 and math.isnan(result.validation_vs_target.rho)
    nothing = pick_snapshots(ITERATIONS, [math.nan] * 5, SOURCE, TARGET)
    assert "validation" not in nothing.picks and "oracle" in nothing.picks
    unknown_target = pick_snapshots(ITERATIONS, VALIDATION, SOURCE, [math.nan, 1.0, math.nan, 2.0, 3.0])
    assert math.isnan(unknown_target.picks["validation"].regret)  # its pick (30) has no target value


def test_unaligned_inputs_are_an_error() -> None:
    with pytest.raises(ValueError, match="unaligned"):
        pick_snapshots([1, 2], [1.0], [1.0, 2.0], [1.0, 2.0])


def test_validation_scores_choose_among_configurations() -> None:
    # configuration A: one very good snapshot; B: many good ones
    a = [0.0, 0.0, 3000.0, 0.0]
    b = [1500.0, 1600.0, 1700.0, 1600.0]
    its = [1, 2, 3, 4]
    best = [validation_score(its, v, "best") for v in (a, b)]
    area = [validation_score(its, v, "threshold_area", threshold=1000.0) for v in (a, b)]
    assert best == [3000.0, 1700.0] and choose(best) == 0
    # A: two triangles of height 2000 and base 2/3 over a span of 3; B: 600 on average over the span
    assert area[0] == pytest.approx(2 * (2000.0 * 2 / 3 / 2) / 3)
    assert area[1] == pytest.approx(((500 + 600) / 2 + (600 + 700) / 2 + (700 + 600) / 2) / 3)
    assert choose(area) == 1
    assert choose([math.nan, math.nan]) is None
    with pytest.raises(ValueError):
        validation_score(its, a, "threshold_area")


def test_mean_over_targets() -> None:
    np.testing.assert_allclose(mean_over_targets([[1.0, 2.0], [3.0, math.nan]]), [2.0, math.nan])
