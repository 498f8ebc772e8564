"""The samples a PPO update learns from: one iteration's rollout, flattened."""

from __future__ import annotations

from typing import NamedTuple

import torch


class PPOBatch(NamedTuple):
    """The flattened samples of one iteration, B = T * N, ready for minibatches."""

    obs: torch.Tensor
    """[B, obs_dim] float32 normalised observations."""
    actions: torch.Tensor
    """[B, act_dim]"""
    logp_old: torch.Tensor
    """[B] log-probabilities under the policy before the update."""
    advantages: torch.Tensor
    """[B] GAE advantages, not yet standardised."""
    returns: torch.Tensor
    """[B] value targets."""
