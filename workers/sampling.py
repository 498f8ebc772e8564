"""Stepping N seeded environments together, with auto-reset and episode bookkeeping.

The interface is small on purpose (`reset`, `step`, `close`, a few attributes) so that callers do not
care how the envs are stepped. Two ways, same results to the last bit:

- the fast path (`workers.fastenv`), for every Hopper and Humanoid env `workers.envs.make` builds,
  adversary variant included: the envs' physics stepped in tight loops of MuJoCo calls over one
  shared `MjModel` (the env's own, edited model), observations and rewards computed in numpy across
  the envs, slices of envs stepped on parallel threads (`mj_step` releases the GIL);
- otherwise, the Gymnasium envs themselves, one after the other.
"""

from __future__ import annotations

import itertools
import weakref
from collections.abc import Mapping
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from workers.envs import make as make_env
from workers.fastenv import EnvBatch, ParallelMap, SliceBuffers, default_threads, fast_spec, make_batch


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

    `fast`: None (default) takes the fast path where it is exact, True insists on it (ValueError
    otherwise), False steps the Gymnasium envs. `threads`: how many threads step the fast path's
    envs (default `workers.fastenv.default_threads`: `ORCH_ENV_THREADS`, else the usable CPUs).
    """

    def __init__(
        self,
        env_name: str,
        num_envs: int,
        seed: int,
        env_kwargs: Mapping[str, Any] | None = None,
        *,
        fast: bool | None = None,
        threads: int | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        self.env_name = env_name
        self.num_envs = num_envs
        self.seed = seed
        kwargs = dict(env_kwargs or {})
        self.single_env = make_env(env_name, **kwargs)
        """one env of the kind stepped, for its spaces and attributes (the fast path never steps it)"""
        obs_space = self.single_env.observation_space
        act_space = self.single_env.action_space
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
        self._dones = np.zeros(n, dtype=bool)
        self._running_returns = np.zeros(n, dtype=np.float64)
        self._running_lengths = np.zeros(n, dtype=np.int64)
        self._episode_returns = np.zeros(n, dtype=np.float64)
        self._episode_lengths = np.zeros(n, dtype=np.int64)
        self._result = StepResult(
            obs=self._obs,
            rewards=self._rewards,
            terminated=self._terminated,
            truncated=self._truncated,
            final_obs=self._final_obs,
            episode_returns=self._episode_returns,
            episode_lengths=self._episode_lengths,
        )
        self._needs_reset = True

        spec = fast_spec(self.single_env) if fast is not False else None
        if fast and spec is None:
            raise ValueError(f"{env_name}: no exact fast path for this env (built with {kwargs})")
        self.fast = spec is not None
        """whether the fast path steps the envs"""
        self.envs: list[gym.Env] = []
        """the Gymnasium envs stepped one by one (empty on the fast path)"""
        self._batches: list[EnvBatch] = []
        self._slices: list[slice] = []
        self._pool: ParallelMap[int] | None = None
        if spec is None:
            self.envs = [self.single_env, *(make_env(env_name, **kwargs) for _ in range(n - 1))]
            return
        count = default_threads(n) if threads is None else max(1, min(int(threads), n))
        bounds = np.linspace(0, n, count + 1).round().astype(int)
        for a, b in itertools.pairwise(bounds):
            self._slices.append(slice(int(a), int(b)))
            buffers = SliceBuffers(
                actions=self._actions[a:b],
                obs=self._obs[a:b],
                final_obs=self._final_obs[a:b],
                rewards=self._rewards[a:b],
                terminated=self._terminated[a:b],
                truncated=self._truncated[a:b],
            )
            self._batches.append(make_batch(spec, buffers))
        self._pool = ParallelMap(range(count), name=f"orch-{env_name.partition('?')[0]}")
        # Helper threads hold only slice indices, so an unclosed VecEnv can still be collected.
        self._finalizer = weakref.finalize(self, self._pool.close)

    @property
    def threads(self) -> int:
        """threads stepping the envs (1 on the Gymnasium path)"""
        return len(self._batches) or 1

    @property
    def last_obs(self) -> np.ndarray:
        """[N, obs_dim] the observations to act on now (the VecEnv's buffer; copy to keep)."""
        if self._needs_reset:
            raise RuntimeError("call VecEnv.reset() before stepping")
        return self._obs

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset env i with seed `seed + i` (`seed` defaults to the constructor's); returns [N, obs_dim]."""
        base = self.seed if seed is None else seed
        if self._pool is not None:
            seeds = [base + i for i in range(self.num_envs)]
            batches, slices = self._batches, self._slices
            self._pool.run(lambda j: batches[j].reset(seeds[slices[j]]))
        else:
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
        # np.clip's Python wrapper costs more than the clipping; maximum then minimum is the same op.
        np.minimum(
            np.maximum(actions, self.action_low, out=self._actions), self.action_high, out=self._actions
        )
        if self._pool is not None:
            self._pool.run(self._step_batch)
            self._record_episodes()
        else:
            self._step_gym()
        return self._result

    def _step_batch(self, j: int) -> None:
        self._batches[j].step()

    def _record_episodes(self) -> None:
        self._running_returns += self._rewards
        self._running_lengths += 1
        np.logical_or(self._terminated, self._truncated, out=self._dones)
        if self._dones.any():
            done = self._dones
            self._episode_returns[done] = self._running_returns[done]
            self._episode_lengths[done] = self._running_lengths[done]
            self._running_returns[done] = 0.0
            self._running_lengths[done] = 0

    def _step_gym(self) -> None:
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

    def running_episode(self, i: int) -> tuple[float, int]:
        """(return so far, steps so far) of env i's unfinished episode."""
        return float(self._running_returns[i]), int(self._running_lengths[i])

    def close(self) -> None:
        if self._pool is not None:
            self._finalizer()
        self.single_env.close()
        for env in self.envs[1:]:
            env.close()

    def __enter__(self) -> VecEnv:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
