import math

import pytest
import torch

from workers.algos.losses import entropy_bonus, policy_loss, value_loss


def test_policy_loss_by_hand() -> None:
    # clip 0.2; ratios and advantages:
    #   1.5,  2 -> min(3.0, 1.2*2 = 2.4)    = 2.4   (clipped)
    #   0.5, -1 -> min(-0.5, 0.8*-1 = -0.8) = -0.8  (clipped)
    #   1.1,  1 -> min(1.1, 1.1)            = 1.1
    #   0.5,  1 -> min(0.5, 0.8)            = 0.5   (outside the range, not clipped)
    # loss = -(2.4 - 0.8 + 1.1 + 0.5) / 4 = -0.8
    ratios = torch.tensor([1.5, 0.5, 1.1, 0.5])
    advantages = torch.tensor([2.0, -1.0, 1.0, 1.0])
    logp_old = torch.tensor([-1.0, 0.0, 2.0, -3.0])
    loss, metrics = policy_loss(logp_old + ratios.log(), logp_old, advantages, clip=0.2)

    assert loss.item() == pytest.approx(-0.8, abs=1e-6)
    assert metrics["policy_loss"].item() == pytest.approx(-0.8, abs=1e-6)
    assert metrics["clip_fraction"].item() == pytest.approx(0.75)
    # (r - 1) - log r: 0.0945349, 0.1931472, 0.0046898, 0.1931472 -> mean 0.1213798
    assert metrics["approx_kl"].item() == pytest.approx(0.1213798, abs=1e-6)


@pytest.mark.parametrize(
    "ratio, advantage, zero_gradient",
    [
        (1.5, 1.0, True),  # above 1 + eps with A > 0: clipped
        (0.5, -1.0, True),  # below 1 - eps with A < 0: clipped
        (1.5, -1.0, False),  # above 1 + eps, but the surrogate wants the ratio down
        (0.5, 1.0, False),  # below 1 - eps, but the surrogate wants the ratio up
        (1.1, 1.0, False),  # inside the range
        (0.9, -1.0, False),  # inside the range
    ],
)
def test_policy_loss_gradient(ratio: float, advantage: float, zero_gradient: bool) -> None:
    logp_old = torch.tensor([0.3])
    logp_new = (logp_old + math.log(ratio)).requires_grad_()
    loss, _ = policy_loss(logp_new, logp_old, torch.tensor([advantage]), clip=0.2)
    loss.backward()
    # d(-ratio * A)/d logp_new = -ratio * A where unclipped
    expected = 0.0 if zero_gradient else -ratio * advantage
    assert logp_new.grad.item() == pytest.approx(expected, abs=1e-6)


def test_policy_loss_at_ratio_one_is_minus_mean_advantage() -> None:
    logp = torch.tensor([0.1, -0.2, 0.3])
    loss, metrics = policy_loss(logp, logp, torch.tensor([1.0, 2.0, -6.0]), clip=0.01)
    assert loss.item() == pytest.approx(1.0)
    assert metrics["approx_kl"].item() == 0.0
    assert metrics["clip_fraction"].item() == 0.0


def test_value_loss_by_hand() -> None:
    # ((1-0)^2 + (2-2)^2 + (3-5)^2) / 3 = 5/3
    loss, metrics = value_loss(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0.0, 2.0, 5.0]))
    assert loss.item() == pytest.approx(5 / 3)
    assert metrics["value_loss"].item() == pytest.approx(5 / 3)


def test_entropy_bonus_rewards_entropy() -> None:
    entropy = torch.tensor([1.0, 2.0, 3.0], requires_grad=True)
    loss, metrics = entropy_bonus(entropy)
    assert loss.item() == pytest.approx(-2.0)
    assert metrics["entropy"].item() == pytest.approx(2.0)
    loss.backward()
    torch.testing.assert_close(entropy.grad, torch.full((3,), -1 / 3))
