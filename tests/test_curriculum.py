"""Adversary curricula: the PS-Curriculum's Uniform(chi * v, v), the last-T window, the saved state."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from workers.algos.curriculum import AdversaryCurriculum, last_t_range, ps_range


def filled(kind: str, newest: int, **kwargs: float) -> AdversaryCurriculum:
    curriculum = AdversaryCurriculum(kind, **kwargs)
    for j in range(newest + 1):
        curriculum.add(j, f"memory://adversary-{j}")
    return curriculum


@pytest.mark.parametrize("chi, newest", [(0.3, 50), (0.5, 37), (0.3, 10), (1.0, 9)])
def test_ps_draws_are_uniform_over_chi_v_to_v(chi: float, newest: int) -> None:
    curriculum = filled("ps", newest, chi=chi)
    rng = np.random.default_rng(1234)
    draws = np.array([curriculum.draw(rng).iteration for _ in range(20_000)])
    support = np.arange(int(np.ceil(round(chi * newest, 9))), newest + 1)
    assert set(np.unique(draws)) == set(support)  # both ends are reached, nothing outside
    counts = np.array([(draws == j).sum() for j in support])
    if len(support) > 1:
        assert stats.chisquare(counts).pvalue > 0.01


def test_ps_draws_scaled_by_v_follow_the_continuous_uniform() -> None:
    """For large v the discrete draw j / v is Uniform(chi, 1) (Kolmogorov-Smirnov)."""
    chi, newest = 0.3, 100_000
    curriculum = filled("ps", 0, chi=chi)
    curriculum.pool = {j: f"u{j}" for j in range(newest + 1)}
    rng = np.random.default_rng(7)
    scaled = np.array([curriculum.draw(rng).iteration for _ in range(5000)]) / newest
    assert stats.kstest(scaled, stats.uniform(loc=chi, scale=1 - chi).cdf).pvalue > 0.01
    # and not, say, Uniform(0, 1): the test has power
    assert stats.kstest(scaled, stats.uniform(loc=0, scale=1).cdf).pvalue < 1e-6


def test_ps_range_takes_chi_as_the_fraction_it_denotes() -> None:
    assert ps_range(10, 0.3) == range(3, 11)  # 0.3 * 10 is 3.0000000000000004 in floats
    assert ps_range(7, 0.5) == range(4, 8)
    assert ps_range(0, 0.3) == range(0, 1)  # v = 0: only the initial adversary
    assert ps_range(9, 1.0) == range(9, 10)
    with pytest.raises(ValueError, match="chi"):
        ps_range(5, 0.0)


def test_last_t_draws_uniformly_from_the_last_t_and_forgets_older_ones() -> None:
    curriculum = filled("last_t", 20, last_t=4)
    assert sorted(curriculum.pool) == [17, 18, 19, 20]
    rng = np.random.default_rng(0)
    draws = np.array([curriculum.draw(rng).iteration for _ in range(8000)])
    counts = np.array([(draws == j).sum() for j in range(17, 21)])
    assert counts.sum() == len(draws)
    assert stats.chisquare(counts).pvalue > 0.01
    assert last_t_range(2, 4) == range(0, 3)  # early on, fewer than T exist


def test_none_always_gives_the_newest() -> None:
    curriculum = filled("none", 5)
    assert {curriculum.draw(np.random.default_rng(s)).iteration for s in range(20)} == {5}
    assert not curriculum.enabled


def test_draws_return_the_stored_uri_and_adds_must_be_consecutive() -> None:
    curriculum = filled("ps", 6, chi=0.5)
    entry = curriculum.draw(np.random.default_rng(3))
    assert entry.uri == f"memory://adversary-{entry.iteration}"
    with pytest.raises(ValueError, match="iteration 9"):
        curriculum.add(9, "memory://x")
    with pytest.raises(ValueError, match="no adversaries"):
        AdversaryCurriculum("ps").draw(np.random.default_rng(0))


@pytest.mark.parametrize("kind", ["none", "last_t", "ps"])
def test_state_round_trips_through_json(kind: str) -> None:
    curriculum = filled(kind, 12, last_t=3, chi=0.3)
    restored = AdversaryCurriculum.from_json(curriculum.to_json())
    assert (restored.kind, restored.last_t, restored.chi) == (kind, 3, 0.3)
    assert restored.pool == curriculum.pool
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    assert [curriculum.draw(a) for _ in range(10)] == [restored.draw(b) for _ in range(10)]


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="curriculum"):
        AdversaryCurriculum("random")
    with pytest.raises(ValueError, match="last_t"):
        AdversaryCurriculum("last_t", last_t=0)
    with pytest.raises(ValueError, match="chi"):
        AdversaryCurriculum("ps", chi=1.5)
