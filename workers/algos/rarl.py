"""RARL, SC-RARL and ACC-RARL (thesis §3.1.3, Fig. 3.7) on PPO.

One outer iteration: `iterations_pro` protagonist iterations on fresh rollouts with the adversary
fixed, then `iterations_adv` adversary iterations on fresh rollouts with the protagonist fixed. In
every rollout both policies sample their actions; the env's action is (protagonist, adversary)
concatenated and the adversary's reward is -r. Each inner iteration is a PPO iteration of the
learning side (`update.ppo_update`, the grid's hyperparameters; entropy_coef for the protagonist,
adversary_entropy_coef for the adversary) with advantages from the critic structure (`critics.py`).

Both policies read observations through one shared running normaliser, updated with every rollout of
both phases. Each policy has its own Adam over its policy and its critic (SC-RARL's adversary: over its
policy alone). A past adversary drawn by a curriculum acts through the normaliser it was stored with.

Snapshot layout (see `workers/snapshot.py` for the protagonist's part, which `load_policy` reads):

    protagonist   policy.*, obs_rms.*, critic.*, optimizer.*   protagonist policy, normaliser, critic, Adam
                  adversary.policy.*, adversary.obs_rms.*      adversary policy (the same normaliser)
                  adversary.critic.*, adversary.optimizer.*    adversary critic (not SC-RARL), Adam
                  reward_rms.* (with reward_normalizer: return)         the return normaliser of both phases
                  rng.*; metadata curriculum (JSON), adversary_max_force, adversary_body (where
                  not the env's default) and PPO's keys
    adversary     adversary.policy.*, adversary.obs_rms.*      what `load_adversary` reads
"""

from __future__ import annotations

import math
import time
import uuid
from typing import TYPE_CHECKING, NamedTuple, cast

import numpy as np
import torch

from db.store import Role, SnapshotStore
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
from workers.algos.critics import (
    CriticValues,
    PhaseTargets,
    critics_of,
    critics_used,
    phase_targets,
)
from workers.algos.curriculum import AdversaryCurriculum
from workers.algos.networks import Critic, GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.algos.rewards import RewardScaling
from workers.algos.rollout import actor_params, normalized_tensor, rollout_values
from workers.algos.update import Backend, UpdateSettings, ppo_update
from workers.envs import make as make_env
from workers.envs.adversary import AdversaryWrapper
from workers.finetune import load_start
from workers.sampling import VecEnv
from workers.snapshot import (
    SnapshotFormatError,
    load_module_tensors,
    load_optimizer_state,
    load_rng_state,
    module_tensors,
    normalizer_from_tensors,
    optimizer_state,
    policy_from_state,
    policy_state,
    rng_state,
)

if TYPE_CHECKING:
    from workers.config import TrainConfig

PROTAGONIST, ADVERSARY = Role.PROTAGONIST, Role.ADVERSARY
ADVERSARY_PREFIX = f"{ADVERSARY.value}."
SUMMED_METRICS = ("rollout_s", "update_s")


class Actor(NamedTuple):
    """A policy and the normaliser its observations go through."""

    policy: GaussianPolicy
    obs_rms: RunningMeanStd


class JointRollout(NamedTuple):
    """T = horizon steps in N envs with both policies acting; per-step tensors are [T, N, ...]."""

    obs: torch.Tensor
    """[T, N, obs_dim] float64 raw observations s_t"""
    next_obs: torch.Tensor
    """[T, N, obs_dim] float64 true next observations (the episode's last one where it ended)"""
    protagonist_actions: torch.Tensor
    """[T, N, pro_dim] float32 sampled protagonist actions, before the env clips them"""
    adversary_actions: torch.Tensor
    """[T, N, adv_dim] float32 sampled adversary actions, before the env clips them"""
    rewards: torch.Tensor
    """[T, N] float32 the env's reward r (the protagonist's; the adversary's is -r)"""
    terminated: torch.Tensor
    """[T, N] bool"""
    dones: torch.Tensor
    """[T, N] bool: terminated or truncated"""
    episode_returns: torch.Tensor
    """[E] float64 env returns of the episodes that finished in this rollout"""
    episode_lengths: torch.Tensor
    """[E] int64"""


class PhaseIteration(NamedTuple):
    """One inner iteration of a phase: its metrics and the episodes that finished in it."""

    metrics: dict[str, float]
    episode_returns: torch.Tensor
    episode_lengths: torch.Tensor


def collect_joint_rollout(
    vec_env: VecEnv,
    protagonist: Actor,
    adversary: Actor,
    horizon: int,
    generator: torch.Generator | None = None,
) -> JointRollout:
    """Step `vec_env` (an adversary env, already reset, built with this `horizon`) with both policies
    sampling: the protagonist fills the first action columns, the adversary the rest."""
    pro_dim, adv_dim = protagonist.policy.act_dim, adversary.policy.act_dim
    if pro_dim + adv_dim != vec_env.act_dim:
        raise ValueError(f"policies act in {pro_dim} + {adv_dim} dims, the env takes {vec_env.act_dim}")
    if vec_env.horizon != horizon:
        raise ValueError(f"the VecEnv collects {vec_env.horizon} steps, not {horizon}")
    noise = torch.randn(horizon, vec_env.num_envs, pro_dim + adv_dim, generator=generator)
    actors = [
        actor_params(protagonist.policy, protagonist.obs_rms),
        actor_params(adversary.policy, adversary.obs_rms, first_column=pro_dim),
    ]
    rollout = vec_env.collect(actors, noise)
    return JointRollout(
        obs=rollout.obs,
        next_obs=rollout.next_obs,
        protagonist_actions=rollout.actions[:, :, :pro_dim].contiguous(),
        adversary_actions=rollout.actions[:, :, pro_dim:].contiguous(),
        rewards=rollout.rewards,
        terminated=rollout.terminated,
        dones=rollout.dones,
        episode_returns=rollout.episode_returns,
        episode_lengths=rollout.episode_lengths,
    )


def critic_values(
    critic: Critic, obs_rms: RunningMeanStd, rollout: JointRollout, tanh_kernel: str = "torch"
) -> CriticValues:
    """V(s_t) and V(s_{t+1}) of a rollout, [T, N] each (the critic's tanh by `tanh_kernel`)."""
    return CriticValues(*rollout_values(critic, obs_rms, rollout.obs, rollout.next_obs, tanh_kernel))


def make_batch(
    obs: torch.Tensor,
    actions: torch.Tensor,
    targets: PhaseTargets,
    policy: GaussianPolicy,
    obs_rms: RunningMeanStd,
    tanh_kernel: str = "torch",
) -> PPOBatch:
    """Flatten one side's samples ([T, N, ...] -> [T * N, ...]); as `ppo.make_ppo_batch`, observations
    and `logp_old` use `obs_rms` (updated with this rollout, or as collected: `update_normalizer`),
    the policy's tanh by `tanh_kernel`."""
    flat_obs = normalized_tensor(obs_rms, obs.reshape(-1, obs.shape[-1]).numpy())
    flat_actions = actions.reshape(-1, actions.shape[-1])
    with torch.no_grad():
        logp_old = policy.log_prob(flat_obs, flat_actions, tanh_kernel)
    return PPOBatch(
        flat_obs,
        flat_actions,
        logp_old,
        targets.advantages.reshape(-1),
        targets.value_targets.reshape(-1),
    )


def load_adversary(store: SnapshotStore, uri: str) -> tuple[GaussianPolicy, RunningMeanStd]:
    """The adversary policy (eval mode) and normaliser of an adversary or protagonist RARL snapshot."""
    tensors, metadata = store.get_tensors(uri)
    return policy_from_state(tensors, metadata, prefix=ADVERSARY_PREFIX)


def adversary_env_dims(config: TrainConfig) -> tuple[int, int, float]:
    """(protagonist action dim, adversary action dim, force bound in use) of the config's source env."""
    probe = cast(AdversaryWrapper, make_env(config.source, **training_env_kwargs(config)))
    try:
        return probe.protagonist_action_dim, probe.adversary_action_dim, probe.adversary_max_force
    finally:
        probe.close()


def summarize_phase(iterations: list[PhaseIteration]) -> dict[str, float]:
    """A phase's metrics: train_return/train_length over every episode that finished in the phase,
    train_episodes and times summed, everything else the mean over the phase's inner iterations."""
    returns = torch.cat([it.episode_returns for it in iterations])
    lengths = torch.cat([it.episode_lengths for it in iterations])
    keys = dict.fromkeys(k for it in iterations for k in it.metrics)
    summary: dict[str, float] = {}
    for key in keys:
        values = [it.metrics[key] for it in iterations if key in it.metrics]
        summary[key] = float(sum(values)) if key in SUMMED_METRICS else float(np.mean(values))
    summary["train_return"] = float(returns.mean()) if returns.numel() else math.nan
    summary["train_length"] = float(lengths.to(torch.float64).mean()) if lengths.numel() else math.nan
    summary["train_episodes"] = float(returns.numel())
    return summary


class RARL:
    """The `Algorithm` for `algorithm: rarl | sc-rarl | acc-rarl`.

    Randomness as in PPO: one torch generator seeded with `config.seed` (network init in the order
    protagonist policy, protagonist critic, adversary policy, adversary critic; action noise; shuffles)
    and one numpy generator for the curriculum's draws; env i is seeded `config.seed + i`, and after
    `load_state` reset with `config.seed + iteration * N + i`.

    `store` keeps the curriculum's adversaries (one small object per iteration with last_t or ps); a
    private in-memory store stands in when None. `backend` (public: it may change between
    iterations): the updates' (`workers.algos.update`).
    """

    roles: tuple[Role, ...] = (PROTAGONIST, ADVERSARY)

    def __init__(
        self, config: TrainConfig, store: SnapshotStore | None = None, backend: Backend = "auto"
    ) -> None:
        if not config.is_rarl:
            raise ValueError(f"RARL runs rarl, sc-rarl or acc-rarl, not {config.algorithm!r}")
        self.config = config
        self.backend: Backend = backend
        self.structure = config.algorithm
        self.total_iterations = config.iterations
        self.store = store if store is not None else SnapshotStore(f"memory://orch-rarl/{uuid.uuid4().hex}")
        self.generator = torch.Generator().manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        pro_dim, adv_dim, self.adversary_max_force = adversary_env_dims(config)
        self.vec_env = VecEnv(
            config.source,
            config.num_envs,
            seed=config.seed,
            env_kwargs=training_env_kwargs(config),
            horizon=config.horizon,
        )
        obs_dim = self.vec_env.obs_dim
        self.protagonist = GaussianPolicy(obs_dim, pro_dim, generator=self.generator)
        protagonist_critic = Critic(obs_dim, generator=self.generator)
        self.adversary = GaussianPolicy(obs_dim, adv_dim, generator=self.generator)
        self.critics: dict[Role, Critic] = {PROTAGONIST: protagonist_critic}
        if ADVERSARY in critics_of(self.structure):
            self.critics[ADVERSARY] = Critic(obs_dim, generator=self.generator)
        self.obs_rms = RunningMeanStd(obs_dim)
        self.optimizers = {
            role: make_adam(
                [
                    *self._policy(role).parameters(),
                    *(c.parameters() if (c := self.critics.get(role)) else ()),
                ],
                config.lr,
            )
            for role in self.roles
        }
        self.curriculum = AdversaryCurriculum(config.curriculum, config.curriculum_last_t, config.chi)
        self.reward_scaling = RewardScaling(
            config.reward_scale, config.reward_normalizer, config.gamma, config.num_envs
        )
        """one scale for the env's reward r in both phases (the adversary learns -r in it)"""
        self.iteration = 0
        self.timesteps = 0
        self.env_starts = EnvStarts(self.vec_env, config.seed)

    def _policy(self, role: Role) -> GaussianPolicy:
        return self.protagonist if role == PROTAGONIST else self.adversary

    # --- training -------------------------------------------------------------------------------
    def iterate(self) -> list[PhaseMetrics]:
        cfg = self.config
        self.env_starts.ensure(self.iteration)
        if self.curriculum.enabled and not self.curriculum.pool:
            self._add_adversary_to_curriculum()  # the initial adversary, iteration 0
        self.iteration += 1
        lr, clip = iteration_schedule(
            cfg.lr, cfg.lr_schedule, cfg.clip, cfg.clip_schedule, self.iteration, self.total_iterations
        )
        set_lr(self.optimizers.values(), lr)

        protagonist = [self.phase_iteration(PROTAGONIST, clip) for _ in range(cfg.iterations_pro)]
        protagonist_timesteps = self.timesteps
        adversary = [self.phase_iteration(ADVERSARY, clip) for _ in range(cfg.iterations_adv)]
        if self.curriculum.enabled:
            self._add_adversary_to_curriculum()
        schedule = {"clip": clip, "lr": lr}
        return [
            PhaseMetrics(PROTAGONIST, protagonist_timesteps, summarize_phase(protagonist) | schedule),
            PhaseMetrics(ADVERSARY, self.timesteps, summarize_phase(adversary) | schedule),
        ]

    def phase_iteration(self, phase: Role, clip: float) -> PhaseIteration:
        """One inner iteration: a fresh rollout, then a PPO update of `phase`'s policy (and the critic
        the structure trains in that phase); the other policy and critic are left as they are."""
        cfg = self.config
        self.env_starts.ensure(self.iteration)
        adversary, adversary_iteration = (
            self._protagonists_adversary()
            if phase == PROTAGONIST
            else (Actor(self.adversary, self.obs_rms), None)
        )
        learner = self._policy(phase)
        started = time.perf_counter()
        rollout = collect_joint_rollout(
            self.vec_env, Actor(self.protagonist, self.obs_rms), adversary, cfg.horizon, self.generator
        )
        collected = time.perf_counter()
        values = {
            name: critic_values(self.critics[name], self.obs_rms, rollout, cfg.tanh_kernel)
            for name in critics_used(self.structure, phase)
        }
        targets = phase_targets(
            self.structure,
            phase,
            self.reward_scaling(rollout.rewards, rollout.dones),
            values,
            rollout.terminated,
            rollout.dones,
            cfg.gamma,
            cfg.lam,
        )
        batch_rms = update_before_batch(
            self.obs_rms, rollout.obs.reshape(-1, self.vec_env.obs_dim).numpy(), cfg.update_normalizer
        )
        actions = rollout.protagonist_actions if phase == PROTAGONIST else rollout.adversary_actions
        batch = make_batch(rollout.obs, actions, targets, learner, batch_rms, cfg.tanh_kernel)
        metrics = ppo_update(
            learner,
            self.critics[targets.trained_critic] if targets.trained_critic else None,
            self.optimizers[phase],
            batch,
            UpdateSettings.of(
                cfg, clip, cfg.entropy_coef if phase == PROTAGONIST else cfg.adversary_entropy_coef
            ),
            generator=self.generator,
            backend=self.backend,
            executor=self.vec_env.executor,
        )
        updated = time.perf_counter()
        self.timesteps += cfg.horizon * cfg.num_envs
        metrics |= {
            "explained_variance": explained_variance(
                targets.baseline.reshape(-1), targets.value_targets.reshape(-1)
            ),
            "rollout_s": collected - started,
            "update_s": updated - collected,
        }
        if adversary_iteration is not None:
            metrics["adversary_iteration"] = float(adversary_iteration)
        return PhaseIteration(metrics, rollout.episode_returns, rollout.episode_lengths)

    def _protagonists_adversary(self) -> tuple[Actor, int]:
        """The adversary of a protagonist rollout and its iteration: the current one, or a draw."""
        if not self.curriculum.enabled:
            return Actor(self.adversary, self.obs_rms), self.iteration - 1
        entry = self.curriculum.draw(self.rng)
        return Actor(*load_adversary(self.store, entry.uri)), entry.iteration

    def _add_adversary_to_curriculum(self) -> None:
        stored = self.store.put_tensors(*self.state_tensors(ADVERSARY))
        self.curriculum.add(self.iteration, stored.uri)

    # --- snapshots ------------------------------------------------------------------------------
    def _metadata(self, role: Role) -> dict[str, str]:
        metadata = progress_metadata(self.config.algorithm, role, self.iteration, self.timesteps) | {
            "adversary_max_force": repr(self.adversary_max_force)
        }
        if self.config.adversary_body is not None:
            metadata["adversary_body"] = self.config.adversary_body
        return metadata

    def state_tensors(self, role: Role = PROTAGONIST) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
        if role not in self.roles:
            raise ValueError(f"RARL has no {role!r} policy")
        role = Role(role)
        adversary_policy = policy_state(self.adversary, self.obs_rms, prefix=ADVERSARY_PREFIX)
        if role == ADVERSARY:
            return assemble([adversary_policy, ({}, self._metadata(role))])
        critics = [(module_tensors(self.critics[PROTAGONIST], "critic"), {}), adversary_policy]
        if ADVERSARY in self.critics:
            critics.append((module_tensors(self.critics[ADVERSARY], f"{ADVERSARY_PREFIX}critic"), {}))
        return assemble(
            [
                policy_state(self.protagonist, self.obs_rms),
                *critics,
                optimizer_state(self.optimizers[PROTAGONIST], "optimizer"),
                optimizer_state(self.optimizers[ADVERSARY], f"{ADVERSARY_PREFIX}optimizer"),
                (self.reward_scaling.state_tensors(), {}),
                rng_state(self.generator, self.rng),
                (
                    {},
                    self._metadata(role)
                    | {"config": self.config.to_json(), "curriculum": self.curriculum.to_json()},
                ),
            ]
        )

    def load_state(self, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> None:
        iteration, timesteps = progress_of(metadata)
        try:
            curriculum = AdversaryCurriculum.from_json(metadata["curriculum"])
        except KeyError as exc:
            raise SnapshotFormatError(f"snapshot has no {exc.args[0]}; it cannot be resumed") from exc
        load_module_tensors(self.protagonist, tensors, "policy")
        load_module_tensors(self.adversary, tensors, f"{ADVERSARY_PREFIX}policy")
        load_module_tensors(self.critics[PROTAGONIST], tensors, "critic")
        if ADVERSARY in self.critics:
            load_module_tensors(self.critics[ADVERSARY], tensors, f"{ADVERSARY_PREFIX}critic")
        self.obs_rms = normalizer_from_tensors(tensors)
        load_optimizer_state(self.optimizers[PROTAGONIST], tensors, metadata, "optimizer")
        load_optimizer_state(self.optimizers[ADVERSARY], tensors, metadata, f"{ADVERSARY_PREFIX}optimizer")
        load_rng_state(self.generator, self.rng, tensors, metadata)
        self.reward_scaling.load_state(tensors)
        self.curriculum = curriculum
        self.iteration, self.timesteps = iteration, timesteps
        self.env_starts.pending = True

    def load_start(
        self, tensors: dict[str, torch.Tensor], metadata: dict[str, str], *, fresh_optimizer: bool
    ) -> None:
        """Start the protagonist from another run's policy, critic and normaliser (and Adam, unless
        `fresh_optimizer`); the adversary starts fresh, reading the loaded normaliser."""
        self.obs_rms = load_start(
            self.protagonist,
            self.critics[PROTAGONIST],
            self.optimizers[PROTAGONIST],
            tensors,
            metadata,
            fresh_optimizer=fresh_optimizer,
        )

    def close(self) -> None:
        self.vec_env.close()
