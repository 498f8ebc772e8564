"""Humanoid-v5 (`gymnasium.envs.mujoco.humanoid_v5.HumanoidEnv`) over a batch.

Humanoid's physics costs several times Hopper's, so the per-env Python here is a small share; the
reward is computed env by env with exactly the expressions of `HumanoidEnv` and its `mass_center`
(the same einsum and sums over the same arrays), which keeps it bit-identical without reasoning about
numpy reduction orders. What does not change between steps (the bodies' total mass) is computed
once, intermediates go to preallocated buffers, the sums call `np.add.reduce` (what `np.sum` calls),
and the contact cost's clip to its range is a scalar min/max (the same value as `np.clip`, NaN
included).
"""

from __future__ import annotations

import mujoco
import numpy as np

from workers.fastenv.batch import EnvBatch, SliceBuffers
from workers.fastenv.spec import FastSpec


def _flat_view(a: np.ndarray) -> np.ndarray:
    flat = a.reshape(-1)
    assert np.shares_memory(flat, a), "MjData arrays are contiguous"
    return flat


class HumanoidBatch(EnvBatch):
    def __init__(self, spec: FastSpec, buffers: SliceBuffers) -> None:
        super().__init__(spec, buffers)
        p = spec.params
        self.forward_weight = p["forward_reward_weight"]
        self.ctrl_weight = p["ctrl_cost_weight"]
        self.contact_weight = p["contact_cost_weight"]
        self.contact_range = p["contact_cost_range"]
        self.healthy_weight = p["healthy_reward"]
        self.terminate_when_unhealthy = bool(p["terminate_when_unhealthy"])
        self.z_range = p["healthy_z_range"]
        self.cfrc_ext = [d.cfrc_ext for d in self.datas]
        # HumanoidEnv._get_obs with every include flag on and the x, y position excluded.
        self.obs_parts = [
            (
                d.qpos[2:],
                d.qvel,
                _flat_view(d.cinert[1:]),
                _flat_view(d.cvel[1:]),
                d.qfrc_actuator[6:],
                _flat_view(d.cfrc_ext[1:]),
            )
            for d in self.datas
        ]
        self.xy_before = [np.zeros(2) for _ in self.datas]
        self.body_mass = self.model.body_mass
        self.total_mass = self.model.body_mass.sum()  # mass_center's denominator
        self.com = np.empty(3)
        self.squared_ctrl = np.empty(self.model.nu)
        self.squared_cfrc = np.empty_like(self.datas[0].cfrc_ext)

    def _simulate(self) -> None:
        model, nstep = self.model, self.frame_skip
        step, rne = mujoco.mj_step, mujoco.mj_rnePostConstraint
        for k, d in enumerate(self.datas):
            self._set_controls(k)
            step(model, d, nstep)
            rne(model, d)

    def _mass_center(self, k: int) -> np.ndarray:
        """`humanoid_v5.mass_center(model, data)` of env k, a new [2] array."""
        np.einsum("b,bj->j", self.body_mass, self.datas[k].xipos, out=self.com)
        return self.com[0:2] / self.total_mass

    def _observe_step(self) -> None:
        b = self.buffers
        min_z, max_z = self.z_range
        min_cost, max_cost = self.contact_range
        # np.sum(a) is np.add.reduce(a, None) behind a Python wrapper that costs as much as the sum
        square, total = np.square, np.add.reduce
        squared_ctrl, squared_cfrc = self.squared_ctrl, self.squared_cfrc
        for k in range(len(self.datas)):
            xy_after = self._mass_center(k)
            xy_velocity = (xy_after - self.xy_before[k]) / self.dt
            x_velocity = xy_velocity[0]
            self.xy_before[k] = xy_after
            np.concatenate(self.obs_parts[k], out=b.final_obs[k])
            is_healthy = min_z < self.qpos[k][2] < max_z
            forward_reward = self.forward_weight * x_velocity
            healthy_reward = is_healthy * self.healthy_weight
            rewards = forward_reward + healthy_reward
            ctrl_cost = self.ctrl_weight * total(square(self.ctrl[k], out=squared_ctrl), None)
            contact_cost = self.contact_weight * total(square(self.cfrc_ext[k], out=squared_cfrc), None)
            contact_cost = min(max(contact_cost, min_cost), max_cost)
            costs = ctrl_cost + contact_cost
            b.rewards[k] = rewards - costs
            b.terminated[k] = (not is_healthy) and self.terminate_when_unhealthy

    def _after_reset(self, k: int) -> None:
        self.xy_before[k] = self._mass_center(k)
        np.concatenate(self.obs_parts[k], out=self.buffers.obs[k])
