"""The RARL family's critic structures (thesis §3.1.3.1, Eq. 3.1) as pure functions.

Every structure reduces to one *baseline* b(s) in the protagonist's reward scale, from which GAE gives
the protagonist's advantages A and value targets R (Eq. 2.35, 2.37); the adversary, whose reward is -r,
gets -A and -R. An adversary critic V_adv learns values of -r, so its protagonist-scale baseline is
-V_adv.

    structure   baseline b(s)                  critics          critic trained in phase
    rarl        V_pro (pro), -V_adv (adv)      pro, adv         pro: V_pro   adv: V_adv
    sc-rarl     V_pro (both phases)            pro              pro: V_pro   adv: none
    acc-rarl    (V_pro(s) - V_adv(s)) / 2      pro, adv         pro: V_pro   adv: V_adv

For acc-rarl this is Eq. 3.1: delta_pro = r + gamma * b(s') - b(s), delta_adv = -delta_pro. Each critic
regresses on the targets of its own phase (A + b for V_pro, -(A + b) for V_adv), so both learn from the
averaged bootstrap but only from their own phase's rewards.

For rarl the adversary's numbers are the same as GAE run on -r with V_adv: GAE is linear in (r, V).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import torch

from db.store import Role
from workers.algos.gae import compute_gae

PROTAGONIST, ADVERSARY = Role.PROTAGONIST, Role.ADVERSARY
PHASES = tuple(Role)
STRUCTURES = ("rarl", "sc-rarl", "acc-rarl")


class CriticValues(NamedTuple):
    """One critic's outputs on a rollout, each in that critic's own reward scale."""

    values: torch.Tensor
    """[T, N] V(s_t)"""
    next_values: torch.Tensor
    """[T, N] V(s_{t+1}) of the true next observation"""


class PhaseTargets(NamedTuple):
    """What one phase's PPO update learns from, in the learning policy's own reward scale."""

    advantages: torch.Tensor
    """[T, N] GAE advantages of the phase's policy (not yet standardised)"""
    value_targets: torch.Tensor
    """[T, N] value targets in the phase's reward scale (A + baseline)"""
    baseline: torch.Tensor
    """[T, N] the baseline the advantages were computed from, in the phase's reward scale"""
    trained_critic: Role | None
    """whose critic regresses on `value_targets` in this phase; None: no critic is trained"""


def _check(structure: str, phase: Role) -> None:
    if structure not in STRUCTURES:
        raise ValueError(f"unknown critic structure {structure!r}: expected one of {', '.join(STRUCTURES)}")
    if phase not in PHASES:
        raise ValueError(f"unknown phase {phase!r}: expected protagonist or adversary")


def critics_of(structure: str) -> tuple[Role, ...]:
    """The critics a structure has: sc-rarl only the protagonist's, the others both."""
    _check(structure, PROTAGONIST)
    return (PROTAGONIST,) if structure == "sc-rarl" else (PROTAGONIST, ADVERSARY)


def critics_used(structure: str, phase: Role) -> tuple[Role, ...]:
    """The critics whose values the phase's advantages need."""
    _check(structure, phase)
    if structure == "acc-rarl":
        return (PROTAGONIST, ADVERSARY)
    if structure == "sc-rarl":
        return (PROTAGONIST,)
    return (phase,)


def trained_critic(structure: str, phase: Role) -> Role | None:
    """The critic a phase trains: its own, except SC-RARL's adversary phase, which trains none."""
    _check(structure, phase)
    if structure == "sc-rarl" and phase == ADVERSARY:
        return None
    return phase


def protagonist_baseline(
    structure: str, phase: Role, critic_values: Mapping[Role, CriticValues]
) -> CriticValues:
    """b(s_t) and b(s_{t+1}) in the protagonist's reward scale (see the module table)."""
    _check(structure, phase)
    missing = [c for c in critics_used(structure, phase) if c not in critic_values]
    if missing:
        raise ValueError(f"{structure} needs the {missing[0]} critic's values in the {phase} phase")
    if structure == "acc-rarl":
        pro, adv = critic_values[PROTAGONIST], critic_values[ADVERSARY]
        return CriticValues((pro.values - adv.values) / 2, (pro.next_values - adv.next_values) / 2)
    if structure == "rarl" and phase == ADVERSARY:
        adv = critic_values[ADVERSARY]
        return CriticValues(-adv.values, -adv.next_values)
    return critic_values[PROTAGONIST]


def phase_targets(
    structure: str,
    phase: Role,
    rewards: torch.Tensor,
    critic_values: Mapping[Role, CriticValues],
    terminated: torch.Tensor,
    dones: torch.Tensor,
    gamma: float,
    lam: float,
) -> PhaseTargets:
    """Advantages and value targets of `phase`'s policy from a rollout of T steps in N envs.

    Shapes: `rewards` (the env's reward r, which the protagonist maximises), `terminated`, `dones`
    and every critic value are [T, N]; so are the outputs. `critic_values` maps protagonist/adversary
    to that critic's outputs, with the normaliser as it was during collection; it needs at least
    `critics_used(structure, phase)`.
    """
    baseline = protagonist_baseline(structure, phase, critic_values)
    advantages, returns = compute_gae(
        rewards, baseline.values, baseline.next_values, terminated, dones, gamma, lam
    )
    values = baseline.values
    if phase == ADVERSARY:
        advantages, returns, values = -advantages, -returns, -values
    return PhaseTargets(advantages, returns, values, trained_critic(structure, phase))
