"""A snapshot as a plain policy callable, `obs -> action`, for use outside orch.

    from workers.policy import load_snapshot_policy
    policy = load_snapshot_policy("file://./orch-store", uri, env=env)
    action = policy(obs)

The action is the deterministic one evaluation takes: the snapshot's frozen normaliser, the policy's
mean action computed as the evaluation job computes it (bit for bit), clipped to the env's action
bounds when an env (or bounds) is given. `orchestrator.policies.load_policy` finds a snapshot by
experiment, run and iteration.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from db.store import SnapshotStore
from workers.algos.networks import GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.evaluate import StackedPolicies
from workers.snapshot import load_policy


class SnapshotPolicy:
    """`policy(obs)`: obs [obs_dim] or [B, obs_dim] → action [act_dim] or [B, act_dim] (float64)."""

    def __init__(
        self,
        policy: GaussianPolicy,
        obs_rms: RunningMeanStd,
        action_low: np.ndarray | None = None,
        action_high: np.ndarray | None = None,
    ) -> None:
        self.policy = policy
        self.obs_rms = obs_rms
        self.obs_dim = policy.obs_dim
        self.act_dim = policy.act_dim
        self.action_low = None if action_low is None else np.asarray(action_low, dtype=np.float64)
        self.action_high = None if action_high is None else np.asarray(action_high, dtype=np.float64)
        self._stacked = StackedPolicies.stack([(policy, obs_rms)])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float64)
        single = x.ndim == 1
        batch = x.reshape(1, -1, self.obs_dim)  # [policies = 1, streams, obs_dim], as the evaluation
        with torch.no_grad():
            actions = self._stacked.mean_actions(self._stacked.normalize(batch))
        out = actions.numpy().reshape(-1, self.act_dim).astype(np.float64)
        if self.action_low is not None and self.action_high is not None:
            np.clip(out, self.action_low, self.action_high, out=out)
        return out[0] if single else out


def load_snapshot_policy(
    store_url: str,
    uri: str,
    *,
    env: gym.Env | None = None,
    action_low: np.ndarray | None = None,
    action_high: np.ndarray | None = None,
) -> SnapshotPolicy:
    """The deterministic policy of the snapshot at `uri`; clipped to `env`'s action space if given."""
    policy, obs_rms = load_policy(SnapshotStore(store_url), uri)
    if env is not None:
        space = env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"the env's actions must be a Box, got {space}")
        action_low, action_high = space.low, space.high
        obs_shape = env.observation_space.shape
        if obs_shape != (policy.obs_dim,) or space.shape != (policy.act_dim,):
            raise ValueError(
                f"the snapshot is for obs_dim={policy.obs_dim}, act_dim={policy.act_dim}; "
                f"the env has observations {obs_shape} and actions {space.shape}"
            )
    return SnapshotPolicy(policy, obs_rms, action_low, action_high)
