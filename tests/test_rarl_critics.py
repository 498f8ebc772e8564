"""Critic structures of the RARL family on a hand-made batch, against values worked out by hand.

One env, three steps, gamma = lambda = 0.5 (so gamma * lambda = 0.25); the episode is cut by the
time limit after the last step, which therefore bootstraps from V(s_3) but passes nothing back.

    r        = [1, 2, 3]
    V_pro(s) = [0.5, 1.0, 1.5]      V_pro(s') = [1.0, 1.5, 2.0]
    V_adv(s) = [-0.3, -0.8, -1.1]   V_adv(s') = [-0.8, -1.1, -2.2]   (values of -r)
"""

from __future__ import annotations

import pytest
import torch

from workers.algos.critics import (
    ADVERSARY,
    PROTAGONIST,
    CriticValues,
    critics_of,
    critics_used,
    phase_targets,
    trained_critic,
)

GAMMA = LAM = 0.5


def column(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64).reshape(-1, 1)


REWARDS = column(1.0, 2.0, 3.0)
VALUES = {
    PROTAGONIST: CriticValues(column(0.5, 1.0, 1.5), column(1.0, 1.5, 2.0)),
    ADVERSARY: CriticValues(column(-0.3, -0.8, -1.1), column(-0.8, -1.1, -2.2)),
}
TERMINATED = column(0, 0, 0).bool()
DONES = column(0, 0, 1).bool()

# Protagonist with its own critic (rarl and sc-rarl protagonist phase):
#   delta = r + 0.5 V_pro(s') - V_pro(s) = [1.0, 1.75, 2.5]
#   A2 = 2.5; A1 = 1.75 + 0.25 * 2.5 = 2.375; A0 = 1.0 + 0.25 * 2.375 = 1.59375; R = A + V_pro
PRO_OWN_A = column(1.59375, 2.375, 2.5)
PRO_OWN_R = column(2.09375, 3.375, 4.0)
# Adversary with its own critic (rarl adversary phase), reward -r:
#   delta = -r + 0.5 V_adv(s') - V_adv(s) = [-1.1, -1.75, -3.0]
#   A2 = -3.0; A1 = -1.75 + 0.25 * -3.0 = -2.5; A0 = -1.1 + 0.25 * -2.5 = -1.725; R = A + V_adv
ADV_OWN_A = column(-1.725, -2.5, -3.0)
ADV_OWN_R = column(-2.025, -3.3, -4.1)
# ACC-RARL (Eq. 3.1): b = (V_pro - V_adv) / 2 = [0.4, 0.9, 1.3], b(s') = [0.9, 1.3, 2.1]
#   delta_pro = r + 0.5 b(s') - b(s) = [1.05, 1.75, 2.75]   (t=0: (-0.5 - 0.3)/2 + 1 + 0.5 (1.0 + 0.8)/2)
#   A2 = 2.75; A1 = 1.75 + 0.25 * 2.75 = 2.4375; A0 = 1.05 + 0.25 * 2.4375 = 1.659375; R = A + b
ACC_A = column(1.659375, 2.4375, 2.75)
ACC_R = column(2.059375, 3.3375, 4.05)

CASES = {
    # (structure, phase): (advantages, value targets, trained critic)
    ("rarl", PROTAGONIST): (PRO_OWN_A, PRO_OWN_R, PROTAGONIST),
    ("rarl", ADVERSARY): (ADV_OWN_A, ADV_OWN_R, ADVERSARY),
    ("sc-rarl", PROTAGONIST): (PRO_OWN_A, PRO_OWN_R, PROTAGONIST),
    # the adversary's advantage is the negative of the protagonist's, from the protagonist's critic
    ("sc-rarl", ADVERSARY): (-PRO_OWN_A, -PRO_OWN_R, None),
    ("acc-rarl", PROTAGONIST): (ACC_A, ACC_R, PROTAGONIST),
    ("acc-rarl", ADVERSARY): (-ACC_A, -ACC_R, ADVERSARY),
}


@pytest.mark.parametrize("structure, phase", sorted(CASES))
def test_advantages_and_value_targets_match_the_hand_computation(structure: str, phase: str) -> None:
    advantages, targets, critic = CASES[(structure, phase)]
    result = phase_targets(structure, phase, REWARDS, VALUES, TERMINATED, DONES, GAMMA, LAM)
    torch.testing.assert_close(result.advantages, advantages)
    torch.testing.assert_close(result.value_targets, targets)
    assert result.trained_critic == critic
    # value targets are advantages plus the baseline the phase's policy used
    torch.testing.assert_close(result.value_targets - result.advantages, result.baseline)


@pytest.mark.parametrize("structure", ["rarl", "sc-rarl", "acc-rarl"])
def test_phases_need_only_the_critics_they_use(structure: str) -> None:
    for phase in (PROTAGONIST, ADVERSARY):
        needed = critics_used(structure, phase)
        only_needed = {name: VALUES[name] for name in needed}
        result = phase_targets(structure, phase, REWARDS, only_needed, TERMINATED, DONES, GAMMA, LAM)
        torch.testing.assert_close(result.advantages, CASES[(structure, phase)][0])
        assert set(needed) <= set(critics_of(structure))
        missing = dict(only_needed)
        missing.pop(needed[-1])
        with pytest.raises(ValueError, match=needed[-1]):
            phase_targets(structure, phase, REWARDS, missing, TERMINATED, DONES, GAMMA, LAM)


def test_critic_inventory() -> None:
    assert critics_of("sc-rarl") == (PROTAGONIST,)
    assert critics_of("rarl") == critics_of("acc-rarl") == (PROTAGONIST, ADVERSARY)
    assert critics_used("acc-rarl", PROTAGONIST) == (PROTAGONIST, ADVERSARY)
    assert critics_used("sc-rarl", ADVERSARY) == (PROTAGONIST,)
    assert trained_critic("sc-rarl", ADVERSARY) is None
    with pytest.raises(ValueError, match="structure"):
        critics_of("ppo")


def test_termination_stops_the_bootstrap_for_both_sides() -> None:
    terminated = column(0, 0, 1).bool()
    result = phase_targets("acc-rarl", ADVERSARY, REWARDS, VALUES, terminated, DONES, GAMMA, LAM)
    # delta_2 = r_2 - b(s_2) = 3 - 1.3 = 1.7; A1 = 1.75 + 0.25 * 1.7; A0 = 1.05 + 0.25 * A1
    a1 = 1.75 + 0.25 * 1.7
    torch.testing.assert_close(result.advantages, -column(1.05 + 0.25 * a1, a1, 1.7))
