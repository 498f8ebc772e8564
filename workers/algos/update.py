"""PPO's update: `epochs` passes of shuffled minibatches over one iteration's batch, by one of two
backends that compute the same thing.

    autograd   `autograd_epochs`: the loss as `workers.algos.losses` writes it, torch's autograd and
               optimizer; the readable reference, and the backend for any network or optimizer
    manual     `workers.algos.manual_update`: the same steps written out by hand (forward, gradients,
               gradient clipping, Adam), a few times faster, for what `manual_update.supports` (the
               standard networks, one plain Adam); tested against the reference
    auto       manual where it is supported, else autograd (what training uses)

The manual backend can run the critic's steps beside the policy's: in another process given a
`CriticExecutor` (an idle env process of the rollout's VecEnv), else on a helper thread where there
is a second CPU (`workers.algos.update_parallel`); the results are the same to the bit. Not with
gradient clipping: the global norm couples each step of the two networks, so they run interleaved.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, cast

import torch

from workers.algos import manual_update, update_parallel
from workers.algos.adam import Adam, AnyAdam
from workers.algos.batch import PPOBatch, UpdatePlan
from workers.algos.losses import entropy_bonus, policy_loss, value_loss
from workers.algos.networks import Critic, GaussianPolicy
from workers.algos.update_parallel import CriticExecutor
from workers.fastenv import default_threads

if TYPE_CHECKING:
    from workers.config import TrainConfig

Backend = Literal["auto", "autograd", "manual"]
BACKENDS: tuple[Backend, ...] = ("auto", "autograd", "manual")
ADVANTAGE_EPS = 1e-8
"""Guards the advantage standardisation against a batch of identical advantages."""


@dataclass(frozen=True, slots=True)
class UpdateSettings:
    """The hyperparameters of one `ppo_update`."""

    clip: float
    """PPO's clipping parameter (this iteration's, after its schedule)."""
    epochs: int
    """Passes over the batch, each a fresh shuffle."""
    minibatch_size: int
    """Samples per gradient step; larger than the batch means the whole batch."""
    entropy_coef: float
    """Weight of the entropy bonus in the loss."""
    vf_coef: float
    """Weight of the value loss in the loss."""
    max_grad_norm: float | None = None
    """Clip each step's gradient, policy and critic together, to this global norm (None: no clipping)."""
    tanh_kernel: str = "torch"
    """The manual backend's tanh (`workers.config.TANH_KERNELS`); autograd's is always torch's."""

    @classmethod
    def of(cls, config: TrainConfig, clip: float, entropy_coef: float) -> UpdateSettings:
        """A training run's settings for an iteration whose clip is `clip`, for a learner whose
        entropy coefficient is `entropy_coef` (RARL's adversary has its own)."""
        return cls(
            clip,
            config.epochs,
            config.minibatch,
            entropy_coef,
            config.vf_coef,
            config.max_grad_norm,
            config.tanh_kernel,
        )


def resolve_backend(
    backend: Backend,
    policy: GaussianPolicy,
    critic: Critic | None,
    optimizer: Adam | torch.optim.Optimizer,
    batch: PPOBatch,
) -> Literal["autograd", "manual"]:
    """The backend `ppo_update` runs for `backend`; `manual` where it is not supported is a ValueError."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if backend == "autograd":
        return "autograd"
    supported = manual_update.supports(policy, critic, optimizer, batch)
    if backend == "manual" and not supported:
        raise ValueError(
            "the manual update does not support these networks or this optimizer; "
            "use backend='autograd' or 'auto'"
        )
    return "manual" if supported else "autograd"


def ppo_update(
    policy: GaussianPolicy,
    critic: Critic | None,
    optimizer: Adam | torch.optim.Optimizer,
    batch: PPOBatch,
    settings: UpdateSettings,
    *,
    generator: torch.Generator | None = None,
    backend: Backend = "auto",
    executor: CriticExecutor | None = None,
) -> dict[str, float]:
    """`settings.epochs` passes over `batch`, each a fresh shuffle cut into minibatches of
    `settings.minibatch_size`.

    A trailing partial minibatch is dropped (as ppo1's `Dataset`); a `minibatch_size` larger than the
    batch means the whole batch. Returns the means over all minibatch steps of `policy_loss`,
    `value_loss`, `entropy`, `approx_kl`, `clip_fraction`. With `critic=None` only the policy learns
    (no value loss, no `value_loss` metric): SC-RARL's adversary phase. `backend`: see the module's
    docstring; `executor`: where the manual backend may run the critic's steps.
    """
    chosen = resolve_backend(backend, policy, critic, optimizer, batch)
    plan = plan_update(batch, settings, generator)
    totals: dict[str, float] | dict[str, torch.Tensor]
    if chosen == "autograd":
        totals = autograd_epochs(policy, critic, optimizer, plan)
    else:
        adam = cast(AnyAdam, optimizer)  # as `manual_update.supports` checked
        if critic is None or plan.steps == 0 or plan.max_grad_norm is not None:
            totals = manual_update.manual_epochs(policy, critic, adam, plan)
        elif executor is not None and update_parallel.fits(executor, batch):
            totals = update_parallel.epochs_with_critic_in(executor, policy, critic, adam, plan)
        elif default_threads(2) >= 2:  # a second CPU (ORCH_ENV_THREADS=1: not)
            totals = update_parallel.epochs_with_critic_on_thread(policy, critic, adam, plan)
        else:
            totals = manual_update.manual_epochs(policy, critic, adam, plan)
    return {key: float(value) / plan.steps for key, value in totals.items()}


def plan_update(batch: PPOBatch, settings: UpdateSettings, generator: torch.Generator | None) -> UpdatePlan:
    """The batch's advantages standardised, and the epochs' shuffles and minibatches drawn up front:
    nothing else draws from `generator` during the update."""
    n = batch.obs.shape[0]
    minibatch_size = min(settings.minibatch_size, n)
    advantages = batch.advantages
    advantages = (advantages - advantages.mean()) / (advantages.std(correction=0) + ADVANTAGE_EPS)
    orders = [torch.randperm(n, generator=generator) for _ in range(settings.epochs)]
    minibatches = [slice(s, s + minibatch_size) for s in range(0, n - minibatch_size + 1, minibatch_size)]
    return UpdatePlan(
        batch,
        advantages,
        orders,
        minibatches,
        settings.clip,
        settings.entropy_coef,
        settings.vf_coef,
        settings.max_grad_norm,
        settings.tanh_kernel,
    )


def autograd_epochs(
    policy: GaussianPolicy,
    critic: Critic | None,
    optimizer: Adam | torch.optim.Optimizer,
    plan: UpdatePlan,
) -> dict[str, torch.Tensor]:
    """The update as one loss over policy and critic, one optimizer step per minibatch, by autograd
    (the gradient clipped to `plan.max_grad_norm` before the step, where that is set).

    Returns the metrics' sums over the minibatch steps."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    batch, advantages, clip, entropy_coef, vf_coef, max_grad_norm = (
        plan.batch, plan.advantages, plan.clip, plan.entropy_coef, plan.vf_coef, plan.max_grad_norm
    )  # fmt: skip
    totals: dict[str, torch.Tensor] = {}
    for order in plan.orders:
        # One gather per epoch; each minibatch is then a contiguous view of the shuffled copies.
        obs_e, actions_e, logp_old_e, adv_e, returns_e = (
            t[order] for t in (batch.obs, batch.actions, batch.logp_old, advantages, batch.returns)
        )
        for mb in plan.minibatches:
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
