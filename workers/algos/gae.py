"""Generalised advantage estimation (Schulman et al. 2016; thesis Eq. 2.34-2.35, 2.37)."""

from __future__ import annotations

import numpy as np
import torch


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    dones: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and value targets of a rollout of T steps in N envs.

    Shapes: every input is [T, N]; both outputs are [T, N].

    - `values[t]` = V(s_t); `next_values[t]` = V(s_{t+1}) of the *true* next observation (the
      episode's final observation if it ended at t, not the observation after the reset).
    - `terminated[t]`: the episode reached a terminal state at t, so nothing is bootstrapped.
    - `dones[t]`: terminated or truncated at t; the recursion stops there. A truncated (time-limit)
      step therefore bootstraps from V(final observation) but gets no advantage from the next episode.

    delta_t = r_t + gamma * (1 - terminated_t) * next_values_t - values_t
    A_t     = delta_t + gamma * lam * (1 - dones_t) * A_{t+1},   A_T = 0
    returns = A + values (the value targets of Eq. 2.37)
    """
    shape = values.shape
    for name, tensor in (
        ("rewards", rewards),
        ("next_values", next_values),
        ("terminated", terminated),
        ("dones", dones),
    ):
        if tensor.shape != shape:
            raise ValueError(f"{name} has shape {tuple(tensor.shape)}, values has {tuple(shape)}")
    if values.dim() != 2:
        raise ValueError(f"expected [T, N] tensors, got shape {tuple(shape)}")

    not_terminated = 1.0 - terminated.to(values.dtype)
    not_done = 1.0 - dones.to(values.dtype)
    deltas = rewards.to(values.dtype) + gamma * not_terminated * next_values - values

    discounts = gamma * lam * not_done
    # The recursion in numpy on [N] rows, two ops a step into preallocated rows: a torch op costs
    # several times a numpy one at this size. Each op is one IEEE multiply or add, so the floats are
    # those of the torch expression deltas[t] + (gamma * lam * not_done[t]) * A_{t+1}.
    advantages = torch.empty_like(values)
    adv, delta, discount = advantages.numpy(), deltas.numpy(), discounts.numpy()
    carried = np.zeros(shape[1:], dtype=adv.dtype)
    for t in reversed(range(shape[0])):
        np.multiply(discount[t], carried, out=carried)
        np.add(delta[t], carried, out=adv[t])
        carried[...] = adv[t]
    return advantages, advantages + values
