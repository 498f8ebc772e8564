"""Hopper-v5 (`gymnasium.envs.mujoco.hopper_v5.HopperEnv`) over a batch, vectorised across its envs.

Everything after the physics is elementwise numpy over the batch's [K, ...] copies of qpos and qvel,
with the operations of `HopperEnv.step` in the same order, so each env's floats are bit-identical to
Gymnasium's. `mj_rnePostConstraint`, which Gymnasium calls after every step, is skipped: it only fills
cacc/cfrc_int/cfrc_ext, which neither Hopper's observation nor the next step reads.
"""

from __future__ import annotations

import mujoco
import numpy as np

from workers.fastenv.batch import EnvBatch, SliceBuffers
from workers.fastenv.spec import FastSpec

VELOCITY_CLIP = 10
"""`HopperEnv._get_obs` clips qvel to ±10."""


class HopperBatch(EnvBatch):
    def __init__(self, spec: FastSpec, buffers: SliceBuffers) -> None:
        super().__init__(spec, buffers)
        p = spec.params
        k, nq, nv = self.num_envs, self.model.nq, self.model.nv
        self.skip = 1 if p["exclude_current_positions_from_observation"] else 0
        self.npos = nq - self.skip
        self.q = np.zeros((k, nq), dtype=np.float64)
        self.v = np.zeros((k, nv), dtype=np.float64)
        self.x_before = np.zeros(k, dtype=np.float64)
        self.forward_weight = p["forward_reward_weight"]
        self.ctrl_weight = p["ctrl_cost_weight"]
        self.healthy_weight = p["healthy_reward"]
        self.terminate_when_unhealthy = bool(p["terminate_when_unhealthy"])
        self.state_range = p["healthy_state_range"]
        self.z_range = p["healthy_z_range"]
        self.angle_range = p["healthy_angle_range"]

    def _simulate(self) -> None:
        np.copyto(self.x_before, self.q[:, 0])
        model, nstep, step = self.model, self.frame_skip, mujoco.mj_step
        q, v, qpos, qvel, ctrl = self.q, self.v, self.qpos, self.qvel, self.ctrl
        actions = self.protagonist_actions
        if self.spec.adversary is None:
            for k, d in enumerate(self.datas):
                ctrl[k][:] = actions[k]
                step(model, d, nstep)
                q[k] = qpos[k]
                v[k] = qvel[k]
        else:
            forces, rows = self.forces, self.force_rows
            for k, d in enumerate(self.datas):
                ctrl[k][:] = actions[k]
                rows[k][:] = forces[k]
                step(model, d, nstep)
                q[k] = qpos[k]
                v[k] = qvel[k]

    def _write_obs(self, out: np.ndarray, q: np.ndarray, v: np.ndarray) -> None:
        out[..., : self.npos] = q[..., self.skip :]
        velocity = out[..., self.npos :]  # np.clip(v, -10, 10) as maximum then minimum (the same op)
        np.minimum(np.maximum(v, -VELOCITY_CLIP, out=velocity), VELOCITY_CLIP, out=velocity)

    def _observe_step(self) -> None:
        b, q, v = self.buffers, self.q, self.v
        x_velocity = (q[:, 0] - self.x_before) / self.dt
        self._write_obs(b.final_obs, q, v)
        # HopperEnv.is_healthy: z, angle = qpos[1:3]; state = state_vector()[2:]
        lo, hi = self.state_range
        state_q = q[:, 2:]
        healthy = np.logical_and(lo < state_q, state_q < hi).all(axis=1)
        healthy &= np.logical_and(lo < v, v < hi).all(axis=1)
        z, angle = q[:, 1], q[:, 2]
        healthy &= (self.z_range[0] < z) & (z < self.z_range[1])
        healthy &= (self.angle_range[0] < angle) & (angle < self.angle_range[1])
        forward_reward = self.forward_weight * x_velocity
        healthy_reward = healthy * self.healthy_weight
        ctrl_cost = self.ctrl_weight * np.sum(np.square(self.protagonist_actions), axis=1)
        np.subtract(forward_reward + healthy_reward, ctrl_cost, out=b.rewards)
        if self.terminate_when_unhealthy:
            np.logical_not(healthy, out=b.terminated)
        else:
            b.terminated[:] = False

    def _after_reset(self, k: int) -> None:
        self.q[k] = self.qpos[k]
        self.v[k] = self.qvel[k]
        self._write_obs(self.buffers.obs[k], self.q[k], self.v[k])
