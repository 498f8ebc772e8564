"""PPO as OpenAI Baselines ppo1 runs it (thesis §2.5, Fig. 2.4, §5.1, Table 5.1).

One iteration: collect `horizon` steps in each of N envs, compute GAE, update the observation
normaliser with the rollout's observations, then `epochs` passes of shuffled minibatches over the
whole rollout with one Adam over policy and critic. As in ppo1: advantages standardised over the
iteration's batch, value loss without clipping, vf_coef 1, no gradient clipping, clip and lr either
constant or multiplied by 1 - (iteration - 1) / total_iterations.

Unlike ppo1, a time-limit truncation bootstraps from V(final observation) (see `gae.py`).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch

from workers.algos import PhaseMetrics, fused_update
from workers.algos.gae import compute_gae
from workers.algos.losses import entropy_bonus, policy_loss, value_loss
from workers.algos.networks import Critic, GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.algos.rollout import actor_params, normalized_tensor
from workers.fastenv import default_threads
from workers.sampling import VecEnv
from workers.snapshot import (
    SnapshotFormatError,
    load_module_tensors,
    load_optimizer_state,
    load_rng_state,
    module_tensors,
    optimizer_state,
    policy_state,
    rng_state,
)

if TYPE_CHECKING:
    from workers.train import TrainConfig

ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-5
ADVANTAGE_EPS = 1e-8
"""Guards the advantage standardisation against a batch of identical advantages."""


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


class PPOBatch(NamedTuple):
    """The flattened samples of one iteration, B = T * N, ready for minibatches."""

    obs: torch.Tensor
    """[B, obs_dim] float32 normalised observations."""
    actions: torch.Tensor
    """[B, act_dim]"""
    logp_old: torch.Tensor
    """[B] log-probabilities under the policy before the update."""
    advantages: torch.Tensor
    """[B] GAE advantages, not yet standardised."""
    returns: torch.Tensor
    """[B] value targets."""


def collect_rollout(
    vec_env: VecEnv,
    policy: GaussianPolicy,
    critic: Critic,
    obs_rms: RunningMeanStd,
    horizon: int,
    generator: torch.Generator | None = None,
) -> RolloutBatch:
    """Step `vec_env` (already reset, built with this `horizon`) with actions sampled from `policy`:
    a_t = mean(s_t) + std * noise_t, the noise drawn here, the stepping in the env processes."""
    if vec_env.horizon != horizon:
        raise ValueError(f"the VecEnv collects {vec_env.horizon} steps, not {horizon}")
    noise = torch.randn(horizon, vec_env.num_envs, vec_env.act_dim, generator=generator)
    rollout = vec_env.collect([actor_params(policy, obs_rms)], noise)
    with torch.no_grad():
        values = critic(normalized_tensor(obs_rms, rollout.obs.numpy()))
        next_values = critic(normalized_tensor(obs_rms, rollout.next_obs.numpy()))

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
) -> PPOBatch:
    """Flatten a rollout; observations normalised and `logp_old` computed with `obs_rms` as it is now.

    ppo1 updates the normaliser before copying the policy into `oldpi`, so the ratio starts at 1 under
    the updated normaliser; calling this after `obs_rms.update` does the same.
    """
    horizon, n, obs_dim = rollout.obs.shape
    obs = normalized_tensor(obs_rms, rollout.obs.reshape(horizon * n, obs_dim).numpy())
    actions = rollout.actions.reshape(horizon * n, -1)
    with torch.no_grad():
        logp_old = policy.log_prob(obs, actions)
    return PPOBatch(obs, actions, logp_old, advantages.reshape(-1), returns.reshape(-1))


def ppo_update(
    policy: GaussianPolicy,
    critic: Critic | None,
    optimizer: torch.optim.Optimizer,
    batch: PPOBatch,
    clip: float,
    epochs: int,
    minibatch_size: int,
    entropy_coef: float,
    vf_coef: float,
    *,
    max_grad_norm: float | None = None,
    generator: torch.Generator | None = None,
    beside: fused_update.Beside | None = None,
) -> dict[str, float]:
    """`epochs` passes over `batch`, each a fresh shuffle cut into minibatches of `minibatch_size`.

    A trailing partial minibatch is dropped (as ppo1's `Dataset`); a `minibatch_size` larger than the
    batch means the whole batch. Returns the means over all minibatch steps of `policy_loss`,
    `value_loss`, `entropy`, `approx_kl`, `clip_fraction`. With `critic=None` only the policy learns
    (no value loss, no `value_loss` metric): SC-RARL's adversary phase.

    Where `fused_update.supports` it (one plain Adam over exactly these networks' parameters, the
    standard networks, no gradient clipping), the steps are the hand-written ones of
    `fused_update.fused_epochs` (`bench/update_speed.py` times both); otherwise autograd's, `_joint_epochs`.
    `beside`: the VecEnv of the rollout, whose idle env processes may take the critic's steps.
    """
    n = batch.obs.shape[0]
    minibatch_size = min(minibatch_size, n)
    advantages = batch.advantages
    advantages = (advantages - advantages.mean()) / (advantages.std(correction=0) + ADVANTAGE_EPS)
    # Nothing else draws from `generator` during the update, so the shuffles can be drawn up front.
    orders = [torch.randperm(n, generator=generator) for _ in range(epochs)]
    minibatches = [slice(s, s + minibatch_size) for s in range(0, n - minibatch_size + 1, minibatch_size)]
    args = (batch, advantages, orders, minibatches, clip, entropy_coef, vf_coef)
    if max_grad_norm is None and fused_update.supports(policy, critic, optimizer, batch):
        # the critic's steps on a second thread where there is a second CPU (ORCH_ENV_THREADS=1: not)
        threads = default_threads(2)
        totals = fused_update.fused_epochs(policy, critic, optimizer, *args, threads=threads, beside=beside)
    else:
        totals = _joint_epochs(policy, critic, optimizer, *args, max_grad_norm)
    steps = len(orders) * len(minibatches)
    return {key: float(value) / steps for key, value in totals.items()}


def _joint_epochs(
    policy: GaussianPolicy,
    critic: Critic | None,
    optimizer: torch.optim.Optimizer,
    batch: PPOBatch,
    advantages: torch.Tensor,
    orders: list[torch.Tensor],
    minibatches: list[slice],
    clip: float,
    entropy_coef: float,
    vf_coef: float,
    max_grad_norm: float | None,
) -> dict[str, torch.Tensor]:
    """The update as one loss over policy and critic, one optimizer step per minibatch, by autograd.

    The reference the hand-written `fused_update.fused_epochs` is tested against, and the path for
    what that does not cover (another optimizer or network, gradient clipping). Returns the metrics'
    sums over the minibatch steps."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    totals: dict[str, torch.Tensor] = {}
    for order in orders:
        # One gather per epoch; each minibatch is then a contiguous view of the shuffled copies.
        obs_e, actions_e, logp_old_e, adv_e, returns_e = (
            t[order] for t in (batch.obs, batch.actions, batch.logp_old, advantages, batch.returns)
        )
        for mb in minibatches:
            obs = obs_e[mb]
            logp, entropy = policy.evaluate_actions(obs, actions_e[mb])
            pg_loss, pg_metrics = policy_loss(logp, logp_old_e[mb], adv_e[mb], clip)
            if critic is not None:
                v_loss, v_metrics = value_loss(critic(obs), returns_e[mb])
            else:
                v_loss, v_metrics = torch.zeros(()), {}
            ent_loss, ent_metrics = entropy_bonus(entropy)
            loss = pg_loss + vf_coef * v_loss + entropy_coef * ent_loss

            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
            optimizer.step()

            for key, value in (pg_metrics | v_metrics | ent_metrics).items():
                totals[key] = totals.get(key, 0.0) + value
    return totals


def schedule_multiplier(schedule: str, iteration: int, total_iterations: int) -> float:
    """ppo1's multiplier for iteration 1..total: 1 (constant) or 1 - (iteration - 1) / total (linear).

    ppo1 computes it before the iteration from the steps done so far, so the first iteration runs at
    the full value and the last at 1/total.
    """
    if schedule == "constant":
        return 1.0
    if schedule == "linear":
        return max(1.0 - (iteration - 1) / total_iterations, 0.0)
    raise ValueError(f"unknown schedule {schedule!r}: expected 'constant' or 'linear'")


def explained_variance(predicted: torch.Tensor, target: torch.Tensor) -> float:
    """1 - Var[target - predicted] / Var[target]; NaN when the targets are constant."""
    target_var = target.var(correction=0)
    if target_var == 0:
        return math.nan
    return float(1.0 - (target - predicted).var(correction=0) / target_var)


def _mean_or_nan(values: torch.Tensor) -> float:
    return float(values.to(torch.float64).mean()) if values.numel() else math.nan


class PPO:
    """The `Algorithm` for `algorithm: ppo`: one policy, one critic, one Adam.

    All randomness (network init, action noise, minibatch shuffles) comes from one torch generator
    seeded with `config.seed`; env i is seeded `config.seed + i`. After `load_state` the envs are reset
    (a mid-episode MuJoCo state is not in the snapshot) with seeds `config.seed + iteration * N + i`,
    so a resumed run does not replay its first episodes.
    """

    roles: tuple[str, ...] = ("protagonist",)

    def __init__(self, config: TrainConfig) -> None:
        self.config = config
        self.total_iterations = config.iterations
        self.generator = torch.Generator().manual_seed(config.seed)
        # PPO draws nothing from numpy; the generator is saved and restored for algorithms built on
        # this one (e.g. RARL curricula) so that they resume exactly too.
        self.rng = np.random.default_rng(config.seed)
        self.vec_env = VecEnv(config.source, config.num_envs, seed=config.seed, horizon=config.horizon)
        obs_dim, act_dim = self.vec_env.obs_dim, self.vec_env.act_dim
        self.policy = GaussianPolicy(obs_dim, act_dim, generator=self.generator)
        self.critic = Critic(obs_dim, generator=self.generator)
        self.obs_rms = RunningMeanStd(obs_dim)
        self.optimizer = torch.optim.Adam(
            [*self.policy.parameters(), *self.critic.parameters()],
            lr=config.lr,
            betas=ADAM_BETAS,
            eps=ADAM_EPS,
            foreach=True,  # bit-identical to the per-tensor loop on CPU, and faster
        )
        self.iteration = 0
        self.timesteps = 0
        self._envs_need_reset = True

    def iterate(self) -> list[PhaseMetrics]:
        cfg = self.config
        if self._envs_need_reset:
            self.vec_env.reset(seed=cfg.seed + self.iteration * cfg.num_envs)
            self._envs_need_reset = False
        self.iteration += 1
        lr = cfg.lr * schedule_multiplier(cfg.lr_schedule, self.iteration, self.total_iterations)
        clip = cfg.clip * schedule_multiplier(cfg.clip_schedule, self.iteration, self.total_iterations)
        for group in self.optimizer.param_groups:
            group["lr"] = lr

        started = time.perf_counter()
        rollout = collect_rollout(
            self.vec_env, self.policy, self.critic, self.obs_rms, cfg.horizon, self.generator
        )
        collected = time.perf_counter()
        advantages, returns = compute_gae(
            rollout.rewards,
            rollout.values,
            rollout.next_values,
            rollout.terminated,
            rollout.dones,
            cfg.gamma,
            cfg.lam,
        )
        self.obs_rms.update(rollout.obs.reshape(-1, self.vec_env.obs_dim).numpy())
        batch = make_ppo_batch(rollout, advantages, returns, self.policy, self.obs_rms)
        metrics = ppo_update(
            self.policy,
            self.critic,
            self.optimizer,
            batch,
            clip=clip,
            epochs=cfg.epochs,
            minibatch_size=cfg.batch_size * cfg.num_envs,
            entropy_coef=cfg.entropy_coef,
            vf_coef=cfg.vf_coef,
            generator=self.generator,
            beside=self.vec_env,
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
        return [PhaseMetrics("protagonist", self.timesteps, metrics)]

    def state_tensors(self, role: str = "protagonist") -> tuple[dict[str, torch.Tensor], dict[str, str]]:
        if role not in self.roles:
            raise ValueError(f"PPO has no {role!r} policy")
        tensors, metadata = policy_state(self.policy, self.obs_rms)
        tensors.update(module_tensors(self.critic, "critic"))
        for part_tensors, part_metadata in (
            optimizer_state(self.optimizer),
            rng_state(self.generator, self.rng),
        ):
            tensors.update(part_tensors)
            metadata.update(part_metadata)
        metadata.update(
            algorithm=self.config.algorithm,
            role=role,
            iteration=str(self.iteration),
            timesteps=str(self.timesteps),
            config=self.config.to_json(),
        )
        return tensors, metadata

    def load_state(self, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> None:
        try:
            iteration, timesteps = int(metadata["iteration"]), int(metadata["timesteps"])
        except KeyError as exc:
            raise SnapshotFormatError(f"snapshot has no {exc.args[0]}; it cannot be resumed") from exc
        load_module_tensors(self.policy, tensors, "policy")
        load_module_tensors(self.critic, tensors, "critic")
        self.obs_rms = RunningMeanStd.from_tensors(
            {k: tensors[f"obs_rms.{k}"] for k in ("mean", "var", "count")}
        )
        load_optimizer_state(self.optimizer, tensors, metadata)
        load_rng_state(self.generator, self.rng, tensors, metadata)
        self.iteration, self.timesteps = iteration, timesteps
        self._envs_need_reset = True

    def close(self) -> None:
        self.vec_env.close()
