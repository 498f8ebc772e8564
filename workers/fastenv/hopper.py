"""Hopper-v5 (`gymnasium.envs.mujoco.hopper_v5.HopperEnv`) over a batch, vectorised across its envs.

Everything after the physics is elementwise numpy over the batch's [K, ...] copies of qpos and qvel,
with the operations of `HopperEnv.step` in the same order, so each env's floats are bit-identical to
Gymnasium's. `mj_rnePostConstraint`, which Gymnasium calls after every step, is skipped: it only fills
cacc/cfrc_int/cfrc_ext, which neither Hopper's observation nor the next step reads. For the same
reason a reset sets the reset state instead of clearing the whole data (`EnvBatch.observation_is_state`).

Inside a rollout (`begin_rollout` .. `end_rollout`) a step records the x positions and health its
reward is made of instead of computing it, and `end_rollout` computes every step's reward at once
with the same elementwise operations over [T, K] arrays: the same floats, in a dozen numpy calls per
rollout instead of a dozen per step.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from workers.fastenv.batch import EnvBatch, SliceBuffers
from workers.fastenv.spec import FastSpec

VELOCITY_CLIP = 10
"""`HopperEnv._get_obs` clips qvel to ±10."""


class RewardLog(NamedTuple):
    """A rollout's reward inputs, row t for step t; all [T, K]."""

    x_before: np.ndarray
    """qpos[0] before the step (float64)"""
    x_after: np.ndarray
    """qpos[0] after the step, before any reset (float64)"""
    healthy: np.ndarray
    """`HopperEnv.is_healthy` after the step (bool)"""


class HopperBatch(EnvBatch):
    observation_is_state = True
    defers_rewards = True

    def __init__(self, spec: FastSpec, buffers: SliceBuffers) -> None:
        super().__init__(spec, buffers)
        p = spec.params
        k, nq, nv = self.num_envs, self.model.nq, self.model.nv
        self.skip = 1 if p["exclude_current_positions_from_observation"] else 0
        self.npos = nq - self.skip
        # [qpos, qvel] of each env, filled by one mj_getState call per env
        self.qv = np.zeros((k, nq + nv), dtype=np.float64)
        self.q, self.v = self.qv[:, :nq], self.qv[:, nq:]
        self.state_spec = int(mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL)
        self.x_before = np.zeros(k, dtype=np.float64)
        # Scalars as 0-d float64 arrays: the same operands to numpy, without converting a Python float
        # on every call.
        self.forward_weight = np.asarray(p["forward_reward_weight"], dtype=np.float64)
        self.ctrl_weight = np.asarray(p["ctrl_cost_weight"], dtype=np.float64)
        self.healthy_weight = np.asarray(p["healthy_reward"], dtype=np.float64)
        self.dt_array = np.asarray(self.dt, dtype=np.float64)
        self.velocity_low = np.asarray(-VELOCITY_CLIP, dtype=np.float64)
        self.velocity_high = np.asarray(VELOCITY_CLIP, dtype=np.float64)
        self.terminate_when_unhealthy = bool(p["terminate_when_unhealthy"])
        # HopperEnv.is_healthy: lo < qpos[2:], qvel < hi; z_lo < qpos[1] < z_hi; a_lo < qpos[2] < a_hi.
        # As one bounds test over [qpos[1:], qvel], qpos[2]'s two ranges merged (strict bounds: exact).
        lo, hi = p["healthy_state_range"]
        (z_lo, z_hi), (a_lo, a_hi) = p["healthy_z_range"], p["healthy_angle_range"]
        self.health_low = np.full(nq - 1 + nv, lo, dtype=np.float64)
        self.health_high = np.full(nq - 1 + nv, hi, dtype=np.float64)
        self.health_low[:2] = z_lo, max(lo, a_lo)
        self.health_high[:2] = z_hi, min(hi, a_hi)
        self.checked = self.qv[:, 1:]
        self._above = np.zeros((k, nq - 1 + nv), dtype=bool)
        self._below = np.zeros((k, nq - 1 + nv), dtype=bool)
        self.healthy = np.zeros(k, dtype=bool)
        self._scratch = self._reward_scratch((k,))
        self.x_now = self.q[:, 0]
        # per env: its MjData, ctrl, action row and state row (views made once)
        self._per_env = list(zip(self.datas, self.ctrl, self.protagonist_actions, self.qv, strict=True))
        self._log: RewardLog | None = None
        self._t = 0

    def _reward_scratch(self, shape: tuple[int, ...]) -> tuple[np.ndarray, ...]:
        """x velocity, forward reward, healthy reward, squared actions, control cost."""
        return (
            np.zeros(shape),
            np.zeros(shape),
            np.zeros(shape),
            np.zeros((*shape, self.protagonist_dim)),
            np.zeros(shape),
        )

    # --- a rollout's rewards at once --------------------------------------------------------------------

    def begin_rollout(self, horizon: int) -> None:
        """Record the next `horizon` steps' reward inputs instead of computing their rewards."""
        log = self._log
        if log is None or log.healthy.shape[0] != horizon:
            shape = (horizon, self.num_envs)
            log = RewardLog(np.zeros(shape), np.zeros(shape), np.zeros(shape, dtype=bool))
        self._log, self._t = log, 0

    def end_rollout(self, actions: np.ndarray, out: np.ndarray) -> None:
        """Every recorded step's reward into `out` [T, K] float64; `actions` [T, K, act_dim] are the
        clipped actions the envs got. Steps after this compute their rewards again."""
        log = self._log
        if log is None or self._t != log.healthy.shape[0]:
            raise RuntimeError(f"end_rollout after {self._t} of the rollout's steps")
        protagonist, scratch = actions[..., : self.protagonist_dim], self._reward_scratch(out.shape)
        self._rewards(log.x_before, log.x_after, log.healthy, protagonist, out, scratch)
        self._t = 0
        self._log = None

    def discard_rollout(self) -> None:
        """Forget a rollout that did not finish; steps compute their rewards again."""
        self._log, self._t = None, 0

    def _rewards(
        self,
        x_before: np.ndarray,
        x_after: np.ndarray,
        healthy: np.ndarray,
        actions: np.ndarray,
        out: np.ndarray,
        scratch: tuple[np.ndarray, ...],
    ) -> None:
        """`HopperEnv.step`'s reward arithmetic, op for op, elementwise over any leading shape."""
        x_velocity, forward, healthy_reward, squares, ctrl_cost = scratch
        np.subtract(x_after, x_before, out=x_velocity)
        np.divide(x_velocity, self.dt_array, out=x_velocity)
        forward_reward = np.multiply(self.forward_weight, x_velocity, out=forward)
        healthy_reward = np.multiply(healthy, self.healthy_weight, out=healthy_reward)
        np.square(actions, out=squares)
        np.add.reduce(squares, axis=-1, out=ctrl_cost)  # np.sum's own reduction
        np.multiply(self.ctrl_weight, ctrl_cost, out=ctrl_cost)
        np.subtract(np.add(forward_reward, healthy_reward, out=forward_reward), ctrl_cost, out=out)

    # --- step --------------------------------------------------------------------------------------------

    def _simulate(self) -> None:
        log = self._log
        np.copyto(self.x_before if log is None else log.x_before[self._t], self.x_now)
        model, nstep, step, get_state, spec = (
            self.model,
            self.frame_skip,
            mujoco.mj_step,
            mujoco.mj_getState,
            self.state_spec,
        )
        if self.spec.adversary is None:
            for d, ctrl, action, state in self._per_env:
                ctrl[:] = action
                step(model, d, nstep)
                get_state(model, d, state, spec)
        else:
            for (d, ctrl, action, state), force_row, force in zip(
                self._per_env, self.force_rows, self.forces, strict=True
            ):
                ctrl[:] = action
                force_row[:] = force
                step(model, d, nstep)
                get_state(model, d, state, spec)

    def _write_obs(self, out: np.ndarray, q: np.ndarray, v: np.ndarray) -> None:
        out[..., : self.npos] = q[..., self.skip :]
        velocity = out[..., self.npos :]  # np.clip(v, -10, 10) as maximum then minimum (the same op)
        np.minimum(np.maximum(v, self.velocity_low, out=velocity), self.velocity_high, out=velocity)

    def _observe_step(self) -> None:
        # HopperEnv.step's arithmetic, op for op, into preallocated arrays
        b, log = self.buffers, self._log
        self._write_obs(b.final_obs, self.q, self.v)
        healthy = self.healthy if log is None else log.healthy[self._t]
        np.less(self.health_low, self.checked, out=self._above)
        np.less(self.checked, self.health_high, out=self._below)
        np.logical_and(self._above, self._below, out=self._above)
        np.logical_and.reduce(self._above, axis=1, out=healthy)  # np.all without its Python wrapper
        if self.terminate_when_unhealthy:
            np.logical_not(healthy, out=b.terminated)
        else:
            b.terminated[:] = False
        if log is None:
            actions = self.protagonist_actions
            self._rewards(self.x_before, self.x_now, healthy, actions, b.rewards, self._scratch)
        else:
            np.copyto(log.x_after[self._t], self.x_now)
            self._t += 1

    def _after_reset(self, k: int) -> None:
        mujoco.mj_getState(self.model, self.datas[k], self.qv[k], self.state_spec)
        self._write_obs(self.buffers.obs[k], self.q[k], self.v[k])
