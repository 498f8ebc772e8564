import pytest
import torch

from workers.algos.gae import compute_gae


def test_hand_computed_with_termination_and_truncation() -> None:
    # gamma = 0.9, lam = 0.5, so gamma * lam = 0.45. Columns are envs, rows are steps.
    # env 0 terminates at t=1 (its V(final obs) = 2.0 must be ignored).
    # env 1 is truncated at t=0 (it bootstraps from V(final obs) = 4.0, and the recursion stops).
    rewards = torch.tensor([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])
    values = torch.tensor([[0.5, 2.0], [1.0, 0.0], [1.5, 1.0]])
    next_values = torch.tensor([[1.0, 4.0], [2.0, 1.0], [0.5, 2.0]])
    terminated = torch.tensor([[False, False], [True, False], [False, False]])
    dones = torch.tensor([[False, True], [True, False], [False, False]])

    advantages, returns = compute_gae(rewards, values, next_values, terminated, dones, 0.9, 0.5)

    # env 0: d2 = 3 + 0.9*0.5 - 1.5 = 1.95;  A2 = 1.95
    #        d1 = 2 + 0 - 1.0     = 1.0;   A1 = 1.0            (terminated: no bootstrap, no A2)
    #        d0 = 1 + 0.9*1.0 - 0.5 = 1.4; A0 = 1.4 + 0.45*1.0 = 1.85
    # env 1: d2 = 1 + 0.9*2.0 - 1.0 = 1.8; A2 = 1.8
    #        d1 = 1 + 0.9*1.0 - 0.0 = 1.9; A1 = 1.9 + 0.45*1.8 = 2.71
    #        d0 = 1 + 0.9*4.0 - 2.0 = 2.6; A0 = 2.6            (truncated: bootstrap, no A1)
    expected_advantages = torch.tensor([[1.85, 2.6], [1.0, 2.71], [1.95, 1.8]])
    expected_returns = torch.tensor([[2.35, 4.6], [2.0, 2.71], [3.45, 2.8]])
    torch.testing.assert_close(advantages, expected_advantages)
    torch.testing.assert_close(returns, expected_returns)


def reference_gae(rewards, values, next_values, terminated, dones, gamma, lam) -> torch.Tensor:
    """A_t = sum_l (gamma*lam)^l delta_{t+l}, summed until (and including) the first done."""
    horizon, n = values.shape
    advantages = torch.zeros(horizon, n, dtype=torch.float64)
    for env in range(n):
        for t in range(horizon):
            total, weight = 0.0, 1.0
            for k in range(t, horizon):
                bootstrap = 0.0 if terminated[k, env] else gamma * float(next_values[k, env])
                delta = float(rewards[k, env]) + bootstrap - float(values[k, env])
                total += weight * delta
                if dones[k, env]:
                    break
                weight *= gamma * lam
            advantages[t, env] = total
    return advantages


@pytest.mark.parametrize("gamma, lam", [(0.99, 0.95), (0.9, 0.0), (1.0, 1.0), (0.5, 0.7)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_explicit_sum(gamma: float, lam: float, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    shape = (12, 3)
    rewards, values, next_values = (torch.randn(shape, generator=g, dtype=torch.float64) for _ in range(3))
    terminated = torch.rand(shape, generator=g) < 0.15
    dones = terminated | (torch.rand(shape, generator=g) < 0.15)

    advantages, returns = compute_gae(rewards, values, next_values, terminated, dones, gamma, lam)

    expected = reference_gae(rewards, values, next_values, terminated, dones, gamma, lam)
    torch.testing.assert_close(advantages, expected)
    torch.testing.assert_close(returns, expected + values)


def test_lam_zero_is_one_step_td() -> None:
    rewards = torch.tensor([[1.0], [2.0]])
    values = torch.tensor([[0.5], [0.25]])
    next_values = torch.tensor([[3.0], [1.0]])
    no = torch.zeros(2, 1, dtype=torch.bool)
    advantages, _ = compute_gae(rewards, values, next_values, no, no, gamma=0.5, lam=0.0)
    # 1 + 0.5*3 - 0.5 = 2.0;  2 + 0.5*1 - 0.25 = 2.25
    torch.testing.assert_close(advantages, torch.tensor([[2.0], [2.25]]))


def test_rejects_mismatched_shapes() -> None:
    x = torch.zeros(4, 2)
    with pytest.raises(ValueError, match="next_values"):
        compute_gae(x, x, torch.zeros(4, 3), x.bool(), x.bool(), 0.99, 0.95)
