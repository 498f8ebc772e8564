"""PPO loss terms as pure functions returning `(loss, metrics)` (thesis Eq. 2.37, 2.39, 2.40).

Every loss is to be minimised; metrics are detached scalars.
"""

from __future__ import annotations

import torch

Metrics = dict[str, torch.Tensor]


def policy_loss(
    logp_new: torch.Tensor, logp_old: torch.Tensor, advantages: torch.Tensor, clip: float
) -> tuple[torch.Tensor, Metrics]:
    """Negative clipped surrogate objective, -L^CLIP (Eq. 2.39).

    Shapes: all inputs [B]. Metrics: `approx_kl` (the low-variance estimator E[(r - 1) - log r]) and
    `clip_fraction` (share of samples whose ratio lies outside [1 - clip, 1 + clip]).
    """
    log_ratio = logp_new - logp_old
    ratio = torch.exp(log_ratio)
    surrogate = ratio * advantages
    clipped_surrogate = torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantages
    loss = -torch.minimum(surrogate, clipped_surrogate).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > clip).to(ratio.dtype).mean()
    return loss, {"policy_loss": loss.detach(), "approx_kl": approx_kl, "clip_fraction": clip_fraction}


def value_loss(values: torch.Tensor, returns: torch.Tensor) -> tuple[torch.Tensor, Metrics]:
    """Mean squared error to the GAE value targets, L^VF (Eq. 2.37); no value clipping, as in ppo1.

    Shapes: both inputs [B].
    """
    loss = (values - returns).square().mean()
    return loss, {"value_loss": loss.detach()}


def entropy_bonus(entropy: torch.Tensor) -> tuple[torch.Tensor, Metrics]:
    """Negative mean policy entropy, so that adding `coef * loss` rewards entropy (Eq. 2.40, 3.2).

    Shapes: `entropy` [B].
    """
    mean_entropy = entropy.mean()
    return -mean_entropy, {"entropy": mean_entropy.detach()}
