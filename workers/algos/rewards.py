"""The scale the critic learns rewards in: `reward_scale` and `reward_normalizer` (thesis §5.1's
Baselines layout; SB3's `VecNormalize(norm_reward=True)`).

Only what GAE and the value targets see changes: advantages are standardised per batch anyway, so
the scale matters through the critic's regression targets. Episode returns are reported from the
env's own rewards.

    reward_normalizer: none     r' = reward_scale * r
    reward_normalizer: return   per env, the discounted return g <- gamma * g + r (reset where an
                                episode ends); after merging each step's [N] returns into a running
                                variance, r' = reward_scale * clip(r / sqrt(var + 1e-8), ±10)
"""

from __future__ import annotations

import numpy as np
import torch

from workers.algos.normalizer import VAR_EPSILON, RunningMeanStd
from workers.snapshot import SnapshotFormatError, Tensors

REWARD_CLIP = 10.0
"""Normalised rewards are clipped to ±REWARD_CLIP (SB3's `clip_reward`)."""
PREFIX = "reward_rms."


def normalize_rewards(
    rewards: np.ndarray, dones: np.ndarray, returns: np.ndarray, rms: RunningMeanStd, gamma: float
) -> np.ndarray:
    """Rewards divided by the running std of the discounted return, step by step.

    Shapes: `rewards` and `dones` [T, N], `returns` [N] (each env's discounted return so far, updated
    in place), `rms` of shape (1,) (updated in place). Row t is divided by the std after merging step
    t's returns, and an env's return restarts after a step where its episode ended. Returns [T, N]
    float64.
    """
    out = np.empty(rewards.shape, dtype=np.float64)
    for t in range(rewards.shape[0]):
        np.multiply(returns, gamma, out=returns)
        np.add(returns, rewards[t], out=returns)
        rms.update(returns[:, None])
        np.divide(rewards[t], np.sqrt(rms.var[0] + VAR_EPSILON), out=out[t])
        returns[dones[t]] = 0.0
    return np.clip(out, -REWARD_CLIP, REWARD_CLIP, out=out)


class RewardScaling:
    """The rewards a run's GAE reads, and the running statistics they need (kept in snapshots)."""

    def __init__(self, scale: float, normalizer: str, gamma: float, num_envs: int) -> None:
        if normalizer not in ("none", "return"):
            raise ValueError(f"reward_normalizer must be none or return, not {normalizer!r}")
        self.scale, self.normalizer, self.gamma = float(scale), normalizer, float(gamma)
        self.returns = np.zeros(num_envs, dtype=np.float64)
        self.rms = RunningMeanStd(1)

    @property
    def identity(self) -> bool:
        """Rewards pass unchanged (the defaults: the same tensor, so training stays bit-identical)."""
        return self.scale == 1.0 and self.normalizer == "none"

    def __call__(self, rewards: torch.Tensor, dones: torch.Tensor) -> torch.Tensor:
        """A rollout's rewards [T, N] (float32) as GAE reads them; `dones` [T, N] bool."""
        if self.identity:
            return rewards
        scaled = rewards.numpy().astype(np.float64)
        if self.normalizer == "return":
            scaled = normalize_rewards(scaled, dones.numpy(), self.returns, self.rms, self.gamma)
        return torch.from_numpy(scaled * self.scale).to(rewards.dtype)

    def restart_episodes(self) -> None:
        """The envs start fresh episodes (a resume): every discounted return restarts at 0."""
        self.returns[:] = 0.0

    def state_tensors(self) -> Tensors:
        """The return statistics (none where they are not used, so default snapshots stay as they were)."""
        if self.normalizer != "return":
            return {}
        return {f"{PREFIX}{k}": v for k, v in self.rms.state_tensors().items()}

    def load_state(self, tensors: Tensors) -> None:
        """The return statistics of a snapshot that `state_tensors` wrote; episodes restart."""
        self.restart_episodes()
        if self.normalizer != "return":
            return
        own = {k[len(PREFIX) :]: v for k, v in tensors.items() if k.startswith(PREFIX)}
        if set(own) != {"mean", "var", "count"}:
            raise SnapshotFormatError(
                "snapshot has no reward_rms.* (the return normaliser): it was not trained with "
                "reward_normalizer: return"
            )
        self.rms = RunningMeanStd.from_tensors(own)
