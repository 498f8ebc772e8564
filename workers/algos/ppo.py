"""PPO as OpenAI Baselines ppo1 runs it (thesis §2.5, Fig. 2.4, §5.1, Table 5.1).

One iteration: collect `horizon` steps in each of N envs, compute GAE, update the observation
normaliser with the rollout's observations (the batch is normalised with the updated statistics, or
with those of the collection: `update_normalizer`), then `epochs` passes of shuffled minibatches
over the whole rollout with one Adam over policy and critic. As in ppo1: advantages standardised
over the iteration's batch, value loss without clipping, vf_coef 1, no gradient clipping, clip and
lr either constant or multiplied by 1 - (iteration - 1) / total_iterations.

Unlike ppo1, a time-limit truncation bootstraps from V(final observation) (see `gae.py`).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch

from db.store import Role
from workers.algos import PhaseMetrics
from workers.algos.batch import PPOBatch
from workers.algos.common import (
    EnvStarts,
    assemble,
    explained_variance,
    iteration_schedule,
    make_adam,
    progress_metadata,
    progress_of,
    set_lr,
    training_env_kwargs,
    update_before_batch,
)
from workers.algos.gae import compute_gae
from workers.algos.networks import Critic, GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.algos.rewards import RewardScaling
from workers.algos.rollout import actor_params, normalized_tensor, rollout_values
from workers.algos.update import Backend, UpdateSettings, ppo_update
from workers.finetune import load_start
from workers.sampling import VecEnv
from workers.snapshot import (
    load_module_tensors,
    load_optimizer_state,
    load_rng_state,
    module_tensors,
    normalizer_from_tensors,
    optimizer_state,
    policy_state,
    rng_state,
)

if TYPE_CHECKING:
    from workers.config import TrainConfig


class RolloutBatch(NamedTuple):
    """One rollout of T = horizon steps in N envs; per-step tensors are shaped [T, N, ...]."""

    obs: torch.Tensor
    """[T, N, obs_dim] float64 raw observations s_t (not normalised)."""
    actions: torch.Tensor
    """[T, N, act_dim] float32 sampled actions, before the env clips them."""
    rewards: torch.Tensor
    """[T, N] float32."""
    values: torch.Tensor
    """[T, N] V(s_t), with the normaliser as it was during collection."""
    next_values: torch.Tensor
    """[T, N] V(s_{t+1}) of the true next observation (the final one where an episode ended)."""
    terminated: torch.Tensor
    """[T, N] bool."""
    dones: torch.Tensor
    """[T, N] bool: terminated or truncated."""
    episode_returns: torch.Tensor
    """[E] float64 returns of the episodes that finished during this rollout."""
    episode_lengths: torch.Tensor
    """[E] int64 lengths of those episodes."""


def collect_rollout(
    vec_env: VecEnv,
    policy: GaussianPolicy,
    critic: Critic,
    obs_rms: RunningMeanStd,
    horizon: int,
    generator: torch.Generator | None = None,
    tanh_kernel: str = "torch",
) -> RolloutBatch:
    """Step `vec_env` (already reset, built with this `horizon`) with actions sampled from `policy`:
    a_t = mean(s_t) + std * noise_t, the noise drawn here, the stepping in the env processes; the
    critic's values with its tanh by `tanh_kernel`."""
    if vec_env.horizon != horizon:
        raise ValueError(f"the VecEnv collects {vec_env.horizon} steps, not {horizon}")
    noise = torch.randn(horizon, vec_env.num_envs, vec_env.act_dim, generator=generator)
    rollout = vec_env.collect([actor_params(policy, obs_rms)], noise)
    values, next_values = rollout_values(critic, obs_rms, rollout.obs, rollout.next_obs, tanh_kernel)

    return RolloutBatch(
        obs=rollout.obs,
        actions=rollout.actions,
        rewards=rollout.rewards,
        values=values,
        next_values=next_values,
        terminated=rollout.terminated,
        dones=rollout.dones,
        episode_returns=rollout.episode_returns,
        episode_lengths=rollout.episode_lengths,
    )


def make_ppo_batch(
    rollout: RolloutBatch,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    policy: GaussianPolicy,
    obs_rms: RunningMeanStd,
    tanh_kernel: str = "torch",
) -> PPOBatch:
    """Flatten a rollout; observations normalised and `logp_old` computed with `obs_rms` (the
    policy's tanh by `tanh_kernel`).

    ppo1 updates the normaliser before copying the policy into `oldpi`, so the ratio starts at 1 under
    the updated normaliser: `update_normalizer: updated` passes `obs_rms` after `obs_rms.update`.
    `collected` passes the statistics the rollout was collected with, so the batch holds the
    observations the policy acted on and `logp_old` is the sampling policy's (SB3's VecNormalize
    stores observations normalised as they were collected).
    """
    horizon, n, obs_dim = rollout.obs.shape
    obs = normalized_tensor(obs_rms, rollout.obs.reshape(horizon * n, obs_dim).numpy())
    actions = rollout.actions.reshape(horizon * n, -1)
    with torch.no_grad():
        logp_old = policy.log_prob(obs, actions, tanh_kernel)
    return PPOBatch(obs, actions, logp_old, advantages.reshape(-1), returns.reshape(-1))


def _mean_or_nan(values: torch.Tensor) -> float:
    return float(values.to(torch.float64).mean()) if values.numel() else math.nan


class PPO:
    """The `Algorithm` for `algorithm: ppo`: one policy, one critic, one Adam.

    All randomness (network init, action noise, minibatch shuffles) comes from one torch generator
    seeded with `config.seed`; env i is seeded `config.seed + i`, and after `load_state` reset as
    `common.EnvStarts` says. `backend` (public: it may change between iterations): the update's
    (`workers.algos.update`).
    """

    roles: tuple[Role, ...] = (Role.PROTAGONIST,)

    def __init__(self, config: TrainConfig, backend: Backend = "auto") -> None:
        self.config = config
        self.backend: Backend = backend
        self.total_iterations = config.iterations
        self.generator = torch.Generator().manual_seed(config.seed)
        # PPO draws nothing from numpy; its generator is in the snapshot as RARL's is.
        self.rng = np.random.default_rng(config.seed)
        self.vec_env = VecEnv(
            config.source,
            config.num_envs,
            seed=config.seed,
            env_kwargs=training_env_kwargs(config),
            horizon=config.horizon,
        )
        obs_dim, act_dim = self.vec_env.obs_dim, self.vec_env.act_dim
        self.policy = GaussianPolicy(obs_dim, act_dim, generator=self.generator)
        self.critic = Critic(obs_dim, generator=self.generator)
        self.obs_rms = RunningMeanStd(obs_dim)
        self.optimizer = make_adam([*self.policy.parameters(), *self.critic.parameters()], config.lr)
        self.reward_scaling = RewardScaling(
            config.reward_scale, config.reward_normalizer, config.gamma, config.num_envs
        )
        self.iteration = 0
        self.timesteps = 0
        self.env_starts = EnvStarts(self.vec_env, config.seed)

    def iterate(self) -> list[PhaseMetrics]:
        cfg = self.config
        self.env_starts.ensure(self.iteration)
        self.iteration += 1
        lr, clip = iteration_schedule(
            cfg.lr, cfg.lr_schedule, cfg.clip, cfg.clip_schedule, self.iteration, self.total_iterations
        )
        set_lr([self.optimizer], lr)

        started = time.perf_counter()
        rollout = collect_rollout(
            self.vec_env, self.policy, self.critic, self.obs_rms, cfg.horizon, self.generator, cfg.tanh_kernel
        )
        collected = time.perf_counter()
        advantages, returns = compute_gae(
            self.reward_scaling(rollout.rewards, rollout.dones),
            rollout.values,
            rollout.next_values,
            rollout.terminated,
            rollout.dones,
            cfg.gamma,
            cfg.lam,
        )
        batch_rms = update_before_batch(
            self.obs_rms, rollout.obs.reshape(-1, self.vec_env.obs_dim).numpy(), cfg.update_normalizer
        )
        batch = make_ppo_batch(rollout, advantages, returns, self.policy, batch_rms, cfg.tanh_kernel)
        metrics = ppo_update(
            self.policy,
            self.critic,
            self.optimizer,
            batch,
            UpdateSettings.of(cfg, clip, cfg.entropy_coef),
            generator=self.generator,
            backend=self.backend,
            executor=self.vec_env.executor,
        )
        updated = time.perf_counter()
        self.timesteps += cfg.horizon * cfg.num_envs

        metrics = {
            "train_return": _mean_or_nan(rollout.episode_returns),
            "train_length": _mean_or_nan(rollout.episode_lengths),
            "train_episodes": float(rollout.episode_returns.numel()),
            **metrics,
            "explained_variance": explained_variance(rollout.values.reshape(-1), returns.reshape(-1)),
            "clip": clip,
            "lr": lr,
            "rollout_s": collected - started,
            "update_s": updated - collected,
        }
        return [PhaseMetrics(Role.PROTAGONIST, self.timesteps, metrics)]

    def state_tensors(self, role: Role = Role.PROTAGONIST) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
        if role not in self.roles:
            raise ValueError(f"PPO has no {role!r} policy")
        return assemble(
            [
                policy_state(self.policy, self.obs_rms),
                (module_tensors(self.critic, "critic"), {}),
                optimizer_state(self.optimizer),
                (self.reward_scaling.state_tensors(), {}),
                rng_state(self.generator, self.rng),
                (
                    {},
                    progress_metadata(self.config.algorithm, Role(role), self.iteration, self.timesteps)
                    | {"config": self.config.to_json()},
                ),
            ]
        )

    def load_state(self, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> None:
        iteration, timesteps = progress_of(metadata)
        load_module_tensors(self.policy, tensors, "policy")
        load_module_tensors(self.critic, tensors, "critic")
        self.obs_rms = normalizer_from_tensors(tensors)
        load_optimizer_state(self.optimizer, tensors, metadata)
        load_rng_state(self.generator, self.rng, tensors, metadata)
        self.reward_scaling.load_state(tensors)
        self.iteration, self.timesteps = iteration, timesteps
        self.env_starts.pending = True

    def load_start(
        self, tensors: dict[str, torch.Tensor], metadata: dict[str, str], *, fresh_optimizer: bool
    ) -> None:
        """Start from another run's policy, critic and normaliser (and Adam, unless `fresh_optimizer`)."""
        self.obs_rms = load_start(
            self.policy, self.critic, self.optimizer, tensors, metadata, fresh_optimizer=fresh_optimizer
        )

    def close(self) -> None:
        self.vec_env.close()
