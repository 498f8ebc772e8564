"""Hopper-v5 (`gymnasium.envs.mujoco.hopper_v5.HopperEnv`) over a batch, vectorised across its envs.

Everything after the physics is elementwise numpy over the batch's [K, ...] copies of qpos and qvel,
with the operations of `HopperEnv.step` in the same order, so each env's floats are bit-identical to
Gymnasium's. `mj_rnePostConstraint`, which Gymnasium calls after every step, is skipped: it only fills
cacc/cfrc_int/cfrc_ext, which neither Hopper's observation nor the next step reads. For the same
reason a reset sets the reset state instead of clearing the whole data (`EnvBatch.observation_is_state`).
"""

from __future__ import annotations

import mujoco
import numpy as np

from workers.fastenv.batch import EnvBatch, SliceBuffers
from workers.fastenv.spec import FastSpec

VELOCITY_CLIP = 10
"""`HopperEnv._get_obs` clips qvel to ±10."""


class HopperBatch(EnvBatch):
    observation_is_state = True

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
        self._x_velocity, self._forward, self._healthy_reward, self._squares, self._ctrl_cost = (
            np.zeros(k),
            np.zeros(k),
            np.zeros(k),
            np.zeros((k, self.protagonist_dim)),
            np.zeros(k),
        )
        self.x_now = self.q[:, 0]
        # per env: its MjData, ctrl, action row and state row (views made once)
        self._per_env = list(zip(self.datas, self.ctrl, self.protagonist_actions, self.qv, strict=True))

    def _simulate(self) -> None:
        np.copyto(self.x_before, self.q[:, 0])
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
        b = self.buffers
        x_velocity = np.subtract(self.x_now, self.x_before, out=self._x_velocity)
        np.divide(x_velocity, self.dt_array, out=x_velocity)
        self._write_obs(b.final_obs, self.q, self.v)
        healthy = self.healthy
        np.less(self.health_low, self.checked, out=self._above)
        np.less(self.checked, self.health_high, out=self._below)
        np.logical_and(self._above, self._below, out=self._above)
        np.logical_and.reduce(self._above, axis=1, out=healthy)  # np.all without its Python wrapper
        forward_reward = np.multiply(self.forward_weight, x_velocity, out=self._forward)
        healthy_reward = np.multiply(healthy, self.healthy_weight, out=self._healthy_reward)
        squares = np.square(self.protagonist_actions, out=self._squares)
        ctrl_cost = np.add.reduce(squares, axis=1, out=self._ctrl_cost)  # np.sum's own reduction
        np.multiply(self.ctrl_weight, ctrl_cost, out=ctrl_cost)
        np.subtract(np.add(forward_reward, healthy_reward, out=forward_reward), ctrl_cost, out=b.rewards)
        if self.terminate_when_unhealthy:
            np.logical_not(healthy, out=b.terminated)
        else:
            b.terminated[:] = False

    def _after_reset(self, k: int) -> None:
        mujoco.mj_getState(self.model, self.datas[k], self.qv[k], self.state_spec)
        self._write_obs(self.buffers.obs[k], self.q[k], self.v[k])
