"""The samples a PPO update learns from (one iteration's rollout, flattened), and the plan of the
update's steps over them."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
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


@dataclass(frozen=True, slots=True)
class UpdatePlan:
    """One update's inputs as `workers.algos.update.plan_update` draws them up before the first step:
    what each backend (`update.autograd_epochs`, `manual_update.ManualRun`, `update_parallel`) runs."""

    batch: PPOBatch
    advantages: torch.Tensor
    """[B] the batch's advantages, standardised over the batch."""
    orders: Sequence[torch.Tensor]
    """One permutation of range(B) per epoch."""
    minibatches: Sequence[slice]
    """Slices of one common length m of each epoch's shuffled batch."""
    clip: float
    entropy_coef: float
    vf_coef: float
    max_grad_norm: float | None = None
    """Each step's gradient, all networks together, clipped to this global norm (None: not clipped)."""
    tanh_kernel: str = "torch"
    """The manual backend's tanh: "torch" or "numpy" (`workers.config.TANH_KERNELS`)."""

    @property
    def steps(self) -> int:
        """Gradient steps: epochs x minibatches."""
        return len(self.orders) * len(self.minibatches)
