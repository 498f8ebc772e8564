"""Stepping N seeded environments together, with auto-reset and episode bookkeeping.

The interface is small on purpose (`reset`, `step`, `close`, a few attributes) so that the inside can
become shared-memory worker processes without touching the callers. Today it steps the envs in this
process, one after the other, into preallocated buffers.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from workers.envs import make as make_env


class StepResult(NamedTuple):
    """What one `VecEnv.step` returns; arrays have a leading N (envs) axis.

    The arrays are the VecEnv's own buffers: the next `step` or `reset` overwrites them, so copy what
    you keep.
    """

    obs: np.ndarray
    """[N, obs_dim] observations to act on next: after an auto-reset where an episode ended."""
    rewards: np.ndarray
    """[N] rewards of this step."""
    terminated: np.ndarray
    """[N] bool: the episode reached a terminal state (no bootstrap)."""
    truncated: np.ndarray
    """[N] bool: the episode was cut by the env's time limit (bootstrap from `final_obs`)."""
    final_obs: np.ndarray
    """[N, obs_dim] the true next observations: the episode's last one where it ended, else = `obs`."""
    episode_returns: np.ndarray
    """[N] undiscounted return of the episode that ended at this step; valid where terminated | truncated."""
    episode_lengths: np.ndarray
    """[N] length of the episode that ended at this step; valid where terminated | truncated."""


class VecEnv:
    """N envs made by `workers.envs.make(env_name, **env_kwargs)`; env i is seeded with `seed + i`.

    Actions are clipped to the action space before they reach the envs (the caller keeps the
    unclipped ones for log-probabilities). An env whose episode ends is reset at once, without a
    seed, so env i plays one reproducible stream of episodes after `reset(seed)`.
    """

    def __init__(
        self,
        env_name: str,
        num_envs: int,
        seed: int,
        env_kwargs: Mapping[str, Any] | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        self.env_name = env_name
        self.num_envs = num_envs
        self.seed = seed
        self.envs = [make_env(env_name, **dict(env_kwargs or {})) for _ in range(num_envs)]
        obs_space = self.envs[0].observation_space
        act_space = self.envs[0].action_space
        if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1):
            raise TypeError(f"{env_name}: observations must be a 1-D Box, got {obs_space}")
        if not (isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1):
            raise TypeError(f"{env_name}: actions must be a 1-D Box, got {act_space}")
        self.obs_dim = int(obs_space.shape[0])
        self.act_dim = int(act_space.shape[0])
        self.action_low = act_space.low.astype(np.float64)
        self.action_high = act_space.high.astype(np.float64)

        n = num_envs
        self._obs = np.zeros((n, self.obs_dim), dtype=np.float64)
        self._final_obs = np.zeros((n, self.obs_dim), dtype=np.float64)
        self._actions = np.zeros((n, self.act_dim), dtype=np.float64)
        self._rewards = np.zeros(n, dtype=np.float64)
        self._terminated = np.zeros(n, dtype=bool)
        self._truncated = np.zeros(n, dtype=bool)
        self._running_returns = np.zeros(n, dtype=np.float64)
        self._running_lengths = np.zeros(n, dtype=np.int64)
        self._episode_returns = np.zeros(n, dtype=np.float64)
        self._episode_lengths = np.zeros(n, dtype=np.int64)
        self._needs_reset = True

    @property
    def last_obs(self) -> np.ndarray:
        """[N, obs_dim] the observations to act on now (the VecEnv's buffer; copy to keep)."""
        if self._needs_reset:
            raise RuntimeError("call VecEnv.reset() before stepping")
        return self._obs

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset env i with seed `seed + i` (`seed` defaults to the constructor's); returns [N, obs_dim]."""
        base = self.seed if seed is None else seed
        for i, env in enumerate(self.envs):
            obs, _ = env.reset(seed=base + i)
            self._obs[i] = obs
        self._running_returns[:] = 0.0
        self._running_lengths[:] = 0
        self._needs_reset = False
        return self._obs

    def step(self, actions: np.ndarray) -> StepResult:
        """Step every env with its row of `actions` [N, act_dim]; auto-reset envs whose episode ended."""
        if self._needs_reset:
            raise RuntimeError("call VecEnv.reset() before stepping")
        if np.shape(actions) != self._actions.shape:
            raise ValueError(f"actions must be shaped {self._actions.shape}, got {np.shape(actions)}")
        np.clip(actions, self.action_low, self.action_high, out=self._actions)
        for i, env in enumerate(self.envs):
            obs, reward, terminated, truncated, _ = env.step(self._actions[i])
            self._final_obs[i] = obs
            self._rewards[i] = reward
            self._terminated[i] = terminated
            self._truncated[i] = truncated
            self._running_returns[i] += reward
            self._running_lengths[i] += 1
            if terminated or truncated:
                self._episode_returns[i] = self._running_returns[i]
                self._episode_lengths[i] = self._running_lengths[i]
                self._running_returns[i] = 0.0
                self._running_lengths[i] = 0
                obs, _ = env.reset()
            self._obs[i] = obs
        return StepResult(
            obs=self._obs,
            rewards=self._rewards,
            terminated=self._terminated,
            truncated=self._truncated,
            final_obs=self._final_obs,
            episode_returns=self._episode_returns,
            episode_lengths=self._episode_lengths,
        )

    def running_episode(self, i: int) -> tuple[float, int]:
        """(return so far, steps so far) of env i's unfinished episode."""
        return float(self._running_returns[i]), int(self._running_lengths[i])

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def __enter__(self) -> VecEnv:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
