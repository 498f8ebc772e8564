"""What PPO's and RARL's collect loops share: rollout storage filled step by step."""

from __future__ import annotations

import numpy as np
import torch

from workers.algos.normalizer import RunningMeanStd
from workers.sampling import StepResult


def normalized_tensor(obs_rms: RunningMeanStd, obs: np.ndarray) -> torch.Tensor:
    """`obs` standardised and clipped by `obs_rms`, as float32 for the networks."""
    return torch.from_numpy(obs_rms.normalize(obs).astype(np.float32))


class RolloutStorage:
    """Buffers shaped [T, N, ...] for one rollout, with numpy views so the loop allocates little.

    Per step the loop calls `add_obs(t, obs)` with the observation it acts on, writes its actions into
    `actions[t]`, steps the env with `actions_np[t]`, then calls `add_step(t, step)`. The observation
    is copied first because the env's step overwrites the buffer it came in.
    """

    def __init__(self, horizon: int, num_envs: int, obs_dim: int, act_dim: int) -> None:
        self.obs = torch.empty(horizon, num_envs, obs_dim, dtype=torch.float64)
        self.next_obs = torch.empty(horizon, num_envs, obs_dim, dtype=torch.float64)
        """the true next observations (an episode's last one where it ended)"""
        self.actions = torch.empty(horizon, num_envs, act_dim, dtype=torch.float32)
        self.rewards = torch.empty(horizon, num_envs, dtype=torch.float32)
        self.terminated = torch.empty(horizon, num_envs, dtype=torch.bool)
        self.dones = torch.empty(horizon, num_envs, dtype=torch.bool)
        """terminated or truncated"""
        self.actions_np = self.actions.numpy()
        self._obs, self._next_obs = self.obs.numpy(), self.next_obs.numpy()
        self._rewards, self._terminated, self._dones = (
            self.rewards.numpy(),
            self.terminated.numpy(),
            self.dones.numpy(),
        )
        self._returns: list[float] = []
        self._lengths: list[int] = []

    def add_obs(self, t: int, obs: np.ndarray) -> None:
        self._obs[t] = obs

    def add_step(self, t: int, step: StepResult) -> None:
        self._rewards[t] = step.rewards
        self._terminated[t] = step.terminated
        np.logical_or(step.terminated, step.truncated, out=self._dones[t])
        self._next_obs[t] = step.final_obs
        done = self._dones[t]
        if done.any():
            self._returns.extend(step.episode_returns[done].tolist())
            self._lengths.extend(step.episode_lengths[done].tolist())

    @property
    def episode_returns(self) -> torch.Tensor:
        """[E] float64 returns of the episodes that finished in this rollout"""
        return torch.tensor(self._returns, dtype=torch.float64)

    @property
    def episode_lengths(self) -> torch.Tensor:
        """[E] int64"""
        return torch.tensor(self._lengths, dtype=torch.int64)
