"""orchestrator.analysis against values computed by hand."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from orchestrator import analysis as an
from orchestrator.grid.labels import configuration_key, configuration_labels


def run(iterations, mean, std=None, episodes=None) -> an.RunEvaluations:  # type: ignore[no-untyped-def]
    return an.RunEvaluations.of(iterations, mean, std, episodes)


# ----------------------------------------------------------------------------------- threshold area


@pytest.mark.parametrize(
    ("x", "y", "threshold", "expected"),
    [
        # all above: trapezoids (10·(50+150)/2 + 10·(150+50)/2) / span 20 = 100
        ([0, 10, 20], [150, 250, 150], 100, 100.0),
        # all below, or touching from below: nothing
        ([0, 10, 20], [10, 100, 50], 100, 0.0),
        # up through the threshold between 0 and 10 (triangle 10·100²/(2·200) = 250), then down to it (500)
        ([0, 10, 20], [0, 200, 100], 100, 750 / 20),
        # a peak between two crossings: triangle of base 10 (crossings at 5 and 15) and height 100 → 500
        ([0, 10, 20], [0, 200, 0], 100, 500 / 20),
        # unsorted input is sorted first
        ([20, 0, 10], [100, 0, 200], 100, 750 / 20),
        # one snapshot: its excess, or 0
        ([7], [130], 100, 30.0),
        ([7], [70], 100, 0.0),
    ],
)
def test_threshold_area_by_hand(x: list[float], y: list[float], threshold: float, expected: float) -> None:
    assert an.threshold_area(x, y, threshold) == pytest.approx(expected)


def test_threshold_area_is_per_iteration_so_snapshot_intervals_compare() -> None:
    line = lambda x: 3.0 * np.asarray(x)  # noqa: E731 - a straight curve, 0 → 3000 over 1000 iterations
    every_10 = np.arange(0, 1001, 10)
    every_50 = np.arange(0, 1001, 50)
    a10 = an.threshold_area(every_10, line(every_10), 1500)
    a50 = an.threshold_area(every_50, line(every_50), 1500)
    # exact: the triangle above 1500 from iteration 500 to 1000 has area 500·1500/2, over a span of 1000
    assert a10 == pytest.approx(375.0)
    assert a50 == pytest.approx(375.0)


def test_threshold_area_of_nothing_is_nan() -> None:
    assert math.isnan(an.threshold_area([], [], 0))


# ------------------------------------------------------------------------------------------- curves


def test_curve_over_seeds_uses_every_iteration_and_counts_the_seeds() -> None:
    a = run([10, 20], [100, 300])
    b = run([10, 20, 30], [300, 300, 600])
    c = an.curve_over_seeds([a, b])
    assert c.iterations.tolist() == [10, 20, 30]
    assert c.mean.tolist() == [200, 300, 600]
    assert c.std.tolist() == [100, 0, 0]  # population std: |100 - 300| / 2
    assert c.n.tolist() == [2, 2, 1]


def test_pool_equals_the_std_of_the_concatenated_episodes() -> None:
    rng = np.random.default_rng(1)
    groups = [rng.normal(100 * i, 10 + i, size=n) for i, n in enumerate((3, 7, 12))]
    n, mean, std = an.pool(
        np.array([len(g) for g in groups]),
        np.array([g.mean() for g in groups]),
        np.array([g.std() for g in groups]),
    )
    everything = np.concatenate(groups)
    assert n == 22
    assert mean == pytest.approx(everything.mean())
    assert std == pytest.approx(everything.std())


def test_curve_over_episodes_pools_the_seeds_episodes() -> None:
    # seed 0 at iteration 1: episodes {1, 3} (mean 2, std 1); seed 1: {5, 5, 5, 5} (mean 5, std 0)
    # pooled: {1, 3, 5, 5, 5, 5}, mean 4, E[x²] = (1 + 9 + 100) / 6, variance 110/6 - 16 = 7/3
    a = run([1], [2.0], [1.0], [2])
    b = run([1], [5.0], [0.0], [4])
    c = an.curve_over_episodes([a, b])
    assert c.mean.tolist() == pytest.approx([4.0])
    assert c.std.tolist() == pytest.approx([math.sqrt(7 / 3)])
    assert c.n.tolist() == [6]


def test_mean_over_targets_keeps_the_iterations_every_target_has() -> None:
    t1 = an.Curve.of_run(run([10, 20, 30], [100, 200, 300]))
    t2 = an.Curve.of_run(run([10, 30], [300, 500]))
    g = an.mean_over_targets([t1, t2])
    assert g.iterations.tolist() == [10, 30]
    assert g.mean.tolist() == [200, 400]
    assert g.std.tolist() == [100, 100]
    assert g.n.tolist() == [2, 2]
    assert len(an.mean_over_targets([])) == 0


def test_best_and_last_picks_the_earliest_best_and_reports_the_gap() -> None:
    c = an.Curve.of_run(run([10, 20, 30, 40], [100, 300, 300, 150], [1, 2, 3, 4]))
    bl = an.best_and_last(c)
    assert bl is not None
    assert (bl.best_iteration, bl.best_mean, bl.best_std) == (20, 300, 2)
    assert (bl.last_iteration, bl.last_mean, bl.last_std) == (40, 150, 4)
    assert bl.gap == 150
    assert an.value_at(c, 30) == (300, 3)
    assert an.value_at(c, 35) is None
    assert an.best_and_last(an.mean_over_targets([])) is None


# ----------------------------------------------------------------------------------- IQM, bootstrap


def test_iqm_is_the_mean_of_the_middle_half() -> None:
    assert an.iqm([8, 1, 7, 2, 6, 3, 5, 4]) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert an.iqm([1, 2, 3, 100]) == pytest.approx(2.5)
    assert math.isnan(an.iqm([]))


def test_bootstrap_is_stratified_by_task() -> None:
    # Each task's runs agree, so resampling runs within tasks always gives the same IQM (5): a zero-width
    # interval. Resampling the pooled scores would mix 0s and 10s and give a wide one.
    iv = an.iqm_interval([[0.0, 0.0, 0.0], [10.0, 10.0, 10.0]], reps=2000)
    assert iv.point == pytest.approx(5.0)
    assert (iv.low, iv.high) == pytest.approx((5.0, 5.0))


def test_bootstrap_percentile_interval_by_hand() -> None:
    # Task A has one run (always resampled to itself), task B two: its resamples (2,2), (2,4), (4,2), (4,4)
    # give IQMs of {1, b, b'} (3 values, nothing trimmed) 5/3, 7/3, 7/3, 3 with probabilities ¼, ½, ¼:
    # the 2.5% and 97.5% percentiles are 5/3 and 3.
    iv = an.iqm_interval([[1.0], [2.0, 4.0]], reps=4000, seed=3)
    assert iv.point == pytest.approx(7 / 3)
    assert iv.low == pytest.approx(5 / 3)
    assert iv.high == pytest.approx(3.0)


def test_bootstrap_interval_brackets_the_iqm_and_is_reproducible() -> None:
    rng = np.random.default_rng(0)
    tasks = [rng.normal(i, 1.0, size=5) for i in range(4)]
    a = an.iqm_interval(tasks, reps=2000, seed=7)
    b = an.iqm_interval(tasks, reps=2000, seed=7)
    assert a == b
    assert a.low < a.point < a.high
    assert a.has_interval


def test_one_seed_has_no_interval() -> None:
    iv = an.iqm_interval([[3.0], [5.0]])
    assert iv.point == pytest.approx(4.0)
    assert not iv.has_interval
    assert math.isnan(an.iqm_interval([]).point)


# ------------------------------------------------------------------------------- permutation test


def test_permutation_test_enumerates_every_split_by_hand() -> None:
    # pooled 1, 2, 3, 4 split 2 + 2 six ways; mean(a) - mean(b) over the splits a = {1,2} {1,3} {1,4}
    # {2,3} {2,4} {3,4}: -2, -1, 0, 0, 1, 2. Observed -2: two of six reach |2|.
    t = an.permutation_test([1, 2], [3, 4])
    assert t.exact and t.permutations == 6
    assert t.difference == pytest.approx(-2.0)
    assert t.pvalue == pytest.approx(2 / 6)


def test_permutation_test_of_fully_separated_groups() -> None:
    # 3 + 3 of 0s and 10s: 20 splits, only the observed one and its mirror reach |10|
    t = an.permutation_test([0, 0, 0], [10, 10, 10])
    assert t.pvalue == pytest.approx(2 / 20)
    # identical groups: every split reaches the observed 0
    assert an.permutation_test([5, 5], [5, 5]).pvalue == pytest.approx(1.0)


def test_permutation_test_samples_when_there_are_too_many_splits() -> None:
    t = an.permutation_test([1, 2], [3, 4], max_exact=5, reps=20_000, seed=1)
    assert not t.exact and t.permutations == 20_000
    assert t.pvalue == pytest.approx(1 / 3, abs=0.015)
    again = an.permutation_test([1, 2], [3, 4], max_exact=5, reps=20_000, seed=1)
    assert again == t


def test_permutation_test_on_the_iqm_ignores_an_outlier() -> None:
    # IQM of 4 values is the mean of the middle two: a 1.5, b 4.5; the means are 250.75 and 4.5
    a, b = [0, 1, 2, 1000], [3, 4, 5, 6]
    assert an.permutation_test(a, b, statistic="iqm").difference == pytest.approx(-3.0)
    assert an.permutation_test(a, b).difference == pytest.approx(246.25)
    with pytest.raises(ValueError, match="statistic"):
        an.permutation_test(a, b, statistic="median")
    assert math.isnan(an.permutation_test([], b).pvalue)


# ----------------------------------------------------------------------------------- rank correlation


def test_rank_correlation_by_hand() -> None:
    # ranks differ by d = (0, 1, -1, 0): ρ = 1 - 6·Σd² / (n(n² - 1)) = 1 - 12/60
    assert an.rank_correlation([1, 2, 3, 4], [10, 30, 20, 40]).rho == pytest.approx(0.8)
    assert an.rank_correlation([1, 2, 3], [5, 7, 100]).rho == pytest.approx(1.0)
    assert an.rank_correlation([1, 2, 3], [3, 2, 1]).rho == pytest.approx(-1.0)
    c = an.rank_correlation([1, 2, math.nan, 4], [1, 2, 3, 4])
    assert (c.rho, c.n) == (pytest.approx(1.0), 3)


@pytest.mark.parametrize(("x", "y"), [([1, 2], [1, 2]), ([1, 1, 1], [1, 2, 3]), ([], [])])
def test_rank_correlation_undefined(x: list[float], y: list[float]) -> None:
    assert math.isnan(an.rank_correlation(x, y).rho)


# ------------------------------------------------------------------------------------ configurations


def test_configurations_ignore_the_seed_and_are_labelled_by_what_varies() -> None:
    base = {"algorithm": "ppo", "clip": 0.01, "lr": 3e-4, "seed": 0, "adversary_entropy_coef": 0.0}
    assert configuration_key(base) == configuration_key({**base, "seed": 5})
    assert configuration_key(base) != configuration_key({**base, "clip": 0.2})
    configs = [
        base,
        {**base, "clip": 0.2},
        {**base, "algorithm": "rarl", "adversary_entropy_coef": 0.001},
    ]
    # clip varies within PPO, so it labels every configuration; the RARL-only key only follows the
    # algorithm here (one RARL configuration), so it adds nothing
    assert configuration_labels(configs) == [
        "ppo clip=0.01",
        "ppo clip=0.2",
        "rarl clip=0.01",
    ]
    assert configuration_labels([base]) == ["ppo"]


def test_labels_of_the_thesis_variants_name_what_is_switched_on() -> None:
    from orchestrator.grid.spec import load_grid

    grid = load_grid(Path(__file__).parent.parent / "configs" / "thesis-hopper-morphology.yaml")
    labels = configuration_labels([r.config for r in grid.runs])
    assert len(set(labels)) == 22
    for expected in (
        "ppo",
        "rarl",
        "sc-rarl entropy_coef=0.001",
        "acc-rarl adversary_entropy_coef=0.001",
        "rarl curriculum=last_t curriculum_last_t=50",
        "acc-rarl chi=0.3 curriculum=ps",
    ):
        assert expected in labels
