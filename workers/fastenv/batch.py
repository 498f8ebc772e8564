"""A slice of envs stepped in one tight loop of MuJoCo calls, writing into the caller's buffers.

An `EnvBatch` owns one `MjData` per env over a shared `MjModel` and reproduces, call for call, what
Gymnasium's MuJoCo env, its `TimeLimit` and orch's `AdversaryWrapper` do on `reset` and `step`: the
same `np_random` streams and reset noise, `ctrl` then `mj_step(nstep=frame_skip)`, the same
observation, reward and termination arithmetic. Subclasses (`hopper.py`, `humanoid.py`) hold the
task's observation and reward; this module holds what they share.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np
from gymnasium.utils import seeding

from workers.fastenv.spec import FastSpec


class SliceBuffers(NamedTuple):
    """Views of the VecEnv's arrays for the K envs of one batch (rows a:b of each)."""

    actions: np.ndarray
    """[K, act_dim] float64 actions, already clipped to the action space (read)"""
    obs: np.ndarray
    """[K, obs_dim] observations to act on next, after auto-resets (written)"""
    final_obs: np.ndarray
    """[K, obs_dim] the step's own next observations (written)"""
    rewards: np.ndarray
    """[K] float64 (written)"""
    terminated: np.ndarray
    """[K] bool (written)"""
    truncated: np.ndarray
    """[K] bool (written)"""
    dones: np.ndarray
    """[K] bool: terminated | truncated (written)"""


class EnvBatch:
    """K copies of the env described by `spec`; env k's rows of `buffers` are its own."""

    observation_is_state = False
    """Whether the task's observation reads only qpos and qvel. Then a reset sets `mj_resetData`'s
    integration state (the signature Gymnasium's own reset check compares) instead of calling it, and
    skips `MujocoEnv.set_state`'s `mj_forward`: the next `mj_step` recomputes every derived quantity
    from that state, so the steps that follow are the same, without clearing the data's ~0.5 MB of
    derived arrays. Otherwise the observation after a reset reads derived arrays as those two calls
    leave them, and a reset makes both."""

    defers_rewards = False
    """Whether `begin_rollout` / `end_rollout` exist: a rollout's rewards computed at its end."""

    def __init__(self, spec: FastSpec, buffers: SliceBuffers) -> None:
        self.spec = spec
        self.model = spec.model
        self.buffers = buffers
        self.num_envs = k = buffers.obs.shape[0]
        self.frame_skip = spec.frame_skip
        self.dt = spec.dt
        self.datas = [mujoco.MjData(self.model) for _ in range(k)]
        # numpy views of MjData memory, made once: `data.qpos` builds a new array object per access.
        self.ctrl = [d.ctrl for d in self.datas]
        self.qpos = [d.qpos for d in self.datas]
        self.qvel = [d.qvel for d in self.datas]
        self.rngs: list[np.random.Generator | None] = [None] * k
        self.integration_spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        scratch = mujoco.MjData(self.model)
        mujoco.mj_resetData(self.model, scratch)
        self.reset_state = np.empty(mujoco.mj_stateSize(self.model, self.integration_spec))
        mujoco.mj_getState(self.model, scratch, self.reset_state, self.integration_spec)
        self.elapsed = np.zeros(k, dtype=np.int64)
        # 0-d arrays as operands: numpy converts a Python number on every call
        self.one = np.ones((), dtype=np.int64)
        self.max_steps = None if spec.max_episode_steps is None else np.asarray(spec.max_episode_steps)
        adversary = spec.adversary
        self.protagonist_dim = adversary.protagonist_dim if adversary else spec.act_dim
        self.protagonist_actions = buffers.actions[:, : self.protagonist_dim]
        if adversary is not None:
            self.forces = np.zeros((k, 3), dtype=np.float64)
            self.force_rows = [d.xfrc_applied[adversary.body_id, :3] for d in self.datas]
            self.adversary_axes = np.asarray(adversary.axes, dtype=np.intp)

    # --- reset ---------------------------------------------------------------------------------------

    def reset(self, seeds: Sequence[int | None]) -> None:
        """Reset every env; env k with `seeds[k]` (None: go on with its generator, as Gymnasium)."""
        for k, seed in enumerate(seeds):
            if seed is not None or self.rngs[k] is None:
                self.rngs[k] = seeding.np_random(seed)[0]
            self._reset_env(k)

    def _reset_env(self, k: int) -> None:
        """`MujocoEnv.reset` without a seed (and TimeLimit's), then the env's observation into obs[k]."""
        spec, rng, d = self.spec, self.rngs[k], self.datas[k]
        assert rng is not None
        # mj_resetData (or its state) also clears xfrc_applied, as AdversaryWrapper.reset does
        if self.observation_is_state:
            mujoco.mj_setState(self.model, d, self.reset_state, self.integration_spec)
        else:
            mujoco.mj_resetData(self.model, d)
        low, high = -spec.reset_noise_scale, spec.reset_noise_scale
        np.add(spec.init_qpos, rng.uniform(low=low, high=high, size=self.model.nq), out=self.qpos[k])
        np.add(spec.init_qvel, rng.uniform(low=low, high=high, size=self.model.nv), out=self.qvel[k])
        if not self.observation_is_state:
            mujoco.mj_forward(self.model, d)
        self.elapsed[k] = 0
        self._after_reset(k)

    # --- step ----------------------------------------------------------------------------------------

    def step(self) -> bool:
        """Step every env with its row of `buffers.actions`; auto-reset those whose episode ended.
        Returns whether any episode ended (then `buffers.dones` says which)."""
        b = self.buffers
        if self.spec.adversary is not None:
            adversary = self.spec.adversary
            clipped = np.clip(b.actions[:, self.protagonist_dim :], -1.0, 1.0)
            self.forces[:, self.adversary_axes] = clipped * adversary.max_force
        self._simulate()
        self._observe_step()
        np.add(self.elapsed, self.one, out=self.elapsed)
        if self.max_steps is not None:
            np.greater_equal(self.elapsed, self.max_steps, out=b.truncated)
        else:
            b.truncated[:] = False
        b.obs[:] = b.final_obs
        done = np.logical_or(b.terminated, b.truncated, out=b.dones)
        if not done.any():
            return False
        for k in done.nonzero()[0]:
            self._reset_env(int(k))
        return True

    def _set_controls(self, k: int) -> None:
        self.ctrl[k][:] = self.protagonist_actions[k]
        if self.spec.adversary is not None:
            self.force_rows[k][:] = self.forces[k]

    def _simulate(self) -> None:
        """Controls in, `mj_step(nstep=frame_skip)` for every env (the GIL is free inside mj_step)."""
        raise NotImplementedError

    def _observe_step(self) -> None:
        """final_obs, rewards and terminated of the step just simulated."""
        raise NotImplementedError

    def _after_reset(self, k: int) -> None:
        """Env k was just reset: write its observation into obs[k] (final_obs[k] keeps the last one)."""
        raise NotImplementedError
