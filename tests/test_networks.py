import math

import pytest
import torch
from torch import nn

from workers.algos.networks import Critic, GaussianPolicy, batch_invariant_forward, normc_

LOG_2PI = math.log(2 * math.pi)


def linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


def row_norms(linear: nn.Linear) -> torch.Tensor:
    return linear.weight.detach().square().sum(dim=1).sqrt()


@pytest.mark.parametrize("std", [1.0, 0.01, 3.0])
def test_normc_gives_each_output_unit_weights_of_norm_std(std: float) -> None:
    weight = torch.empty(7, 13)
    normc_(weight, std, torch.Generator().manual_seed(0))
    torch.testing.assert_close(weight.square().sum(dim=1).sqrt(), torch.full((7,), std))


@pytest.mark.parametrize("obs_dim, act_dim, hidden", [(11, 3, (64, 64)), (348, 17, (64, 64)), (4, 2, (8,))])
def test_policy_init_is_ppo1s(obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
    policy = GaussianPolicy(obs_dim, act_dim, hidden, generator=torch.Generator().manual_seed(0))
    layers = linears(policy)
    assert [(m.in_features, m.out_features) for m in layers] == list(
        zip((obs_dim, *hidden), (*hidden, act_dim), strict=True)
    )
    for layer in layers[:-1]:
        torch.testing.assert_close(row_norms(layer), torch.ones(layer.out_features))
    torch.testing.assert_close(row_norms(layers[-1]), torch.full((act_dim,), 0.01))
    assert all(torch.count_nonzero(m.bias) == 0 for m in layers)
    assert torch.equal(policy.log_std.detach(), torch.zeros(act_dim))
    assert sum(isinstance(m, nn.Tanh) for m in policy.modules()) == len(hidden)


def test_critic_init_and_shape() -> None:
    critic = Critic(11, generator=torch.Generator().manual_seed(0))
    for layer in linears(critic):
        torch.testing.assert_close(row_norms(layer), torch.ones(layer.out_features))
    assert critic(torch.zeros(5, 11)).shape == (5,)
    assert critic(torch.zeros(4, 5, 11)).shape == (4, 5)


def test_same_generator_seed_same_weights() -> None:
    a = GaussianPolicy(11, 3, generator=torch.Generator().manual_seed(7))
    b = GaussianPolicy(11, 3, generator=torch.Generator().manual_seed(7))
    c = GaussianPolicy(11, 3, generator=torch.Generator().manual_seed(8))
    assert all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters(), strict=True))
    assert not torch.equal(a.mean_net[0].weight, c.mean_net[0].weight)


def test_log_prob_and_entropy_by_hand() -> None:
    policy = GaussianPolicy(2, 2, hidden=(4,))
    with torch.no_grad():
        for layer in linears(policy):
            layer.weight.zero_()
        policy.mean_net[-1].bias.copy_(torch.tensor([1.0, -1.0]))  # mean (1, -1) for every obs
        policy.log_std.copy_(torch.tensor([0.0, math.log(2.0)]))  # std (1, 2)
    obs = torch.zeros(1, 2)
    actions = torch.tensor([[2.0, 3.0]])
    # log N(2; 1, 1) + log N(3; -1, 2) = (-0.5 - 0.5 log 2pi) + (-0.5*(4/2)^2 - log 2 - 0.5 log 2pi)
    expected_logp = -0.5 - 2.0 - math.log(2.0) - LOG_2PI
    # sum of 0.5 + 0.5 log 2pi + log std
    expected_entropy = 1.0 + LOG_2PI + math.log(2.0)
    assert policy.log_prob(obs, actions).item() == pytest.approx(expected_logp)
    assert policy.entropy(obs).item() == pytest.approx(expected_entropy)
    logp, entropy = policy.evaluate_actions(obs, actions)
    assert (logp.item(), entropy.item()) == pytest.approx((expected_logp, expected_entropy))
    torch.testing.assert_close(policy.mean_action(obs), torch.tensor([[1.0, -1.0]]))
    noise = torch.tensor([[1.0, 0.5]])
    torch.testing.assert_close(policy.sample(obs, noise), torch.tensor([[2.0, 0.0]]))


@pytest.mark.parametrize("obs_dim, batch", [(11, 32), (11, 7), (348, 32), (348, 100)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batch_invariant_forward(obs_dim: int, batch: int, dtype: torch.dtype) -> None:
    policy = GaussianPolicy(obs_dim, 3, generator=torch.Generator().manual_seed(0)).to(dtype)
    obs = torch.randn(batch, obs_dim, generator=torch.Generator().manual_seed(1), dtype=dtype)
    with torch.no_grad():
        batched = policy.mean_action(obs, batch_invariant=True)
        one_by_one = torch.cat(
            [policy.mean_action(obs[i : i + 1], batch_invariant=True) for i in range(batch)]
        )
        uneven = torch.cat([batch_invariant_forward(policy.mean_net, chunk) for chunk in obs.split(5)])
        assert torch.equal(batched, one_by_one)
        assert torch.equal(batched, uneven)
        torch.testing.assert_close(batched, policy.mean_action(obs))
