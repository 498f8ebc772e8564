"""The hand-written update's critic steps run apart from the policy's: on a helper thread, or in a
process that shares memory with this one (an idle env process of the rollout's VecEnv).

Both are `ManualRun` with `critic_apart` (see `workers.algos.manual_update`: the two networks'
steps are independent), and give the same parameters, Adam state and metrics as one thread, to the
bit. Thread-level parallelism buys little: a step is many small ops, and the two threads queue for
the GIL. The env processes sit idle during the update, so the critic's steps go there: its batch
through the executor's shared `LearnerBuffers`, its parameters, Adam moments and the shuffles
pickled (a few KiB, and the orders), the same ops as on a thread.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol, cast

import numpy as np
import torch

from workers.algos.adam import Adam, AnyAdam
from workers.algos.batch import PPOBatch, UpdatePlan
from workers.algos.flat_buffers import FlatAdam, Workspace, first_linear, store_adam
from workers.algos.manual_update import CriticStep, ManualRun, critic_epochs, in_metric_order
from workers.algos.networks import Critic, GaussianPolicy
from workers.sampling import LearnerBuffers


class Pending(Protocol):
    def result(self) -> Any:
        """Wait for the work and return its value (or raise its error)."""
        ...


class CriticExecutor(Protocol):
    """Somewhere beside this process a function can run on buffers both share
    (`workers.sampling.VecEnv.executor`)."""

    buffers: LearnerBuffers

    def start(self, fn: Callable[..., Any], *args: Any) -> Pending:
        """Run `fn(buffers, *args)` there while the caller goes on; `fn` importable by name, `args`
        picklable."""
        ...


def epochs_with_critic_on_thread(
    policy: GaussianPolicy,
    critic: Critic,
    optimizer: AnyAdam,
    plan: UpdatePlan,
) -> dict[str, float]:
    """`manual_epochs` with the critic's steps on a helper thread (torch releases the GIL inside its
    ops). Nothing is written back if either side fails."""
    run = ManualRun(policy, critic, optimizer, plan, critic_apart=True)
    failure: list[BaseException] = []

    def critic_side(num_threads: int) -> None:
        try:
            torch.set_num_threads(num_threads)  # a new thread starts with torch's default
            run.critic_epochs()
        except BaseException as exc:
            failure.append(exc)

    helper = threading.Thread(
        target=critic_side, args=(torch.get_num_threads(),), name="orch-critic-update", daemon=True
    )
    helper.start()
    try:
        run.policy_epochs()
    finally:
        helper.join()
    if failure:
        raise failure[0]
    return run.finish()


class CriticJob(NamedTuple):
    """What another process needs to run a critic's hand-written steps (all numpy, picklable)."""

    obs_dim: int
    hidden: tuple[int, ...]
    params: list[np.ndarray]
    """the critic's parameters in `parameters()` order"""
    state: list[tuple[float, np.ndarray, np.ndarray]] | None
    """(step, exp_avg, exp_avg_sq) per parameter; None before the first Adam step"""
    adam: dict[str, Any]
    """lr, betas, eps"""
    rows: int
    """the batch's B; its observations and targets are the learner buffers' first B rows"""
    orders: list[np.ndarray]
    minibatch_size: int
    minibatches: int
    vf_coef: float
    tanh_kernel: str = "torch"


class CriticResult(NamedTuple):
    params: list[np.ndarray]
    state: list[tuple[float, np.ndarray, np.ndarray]]
    totals: dict[str, float]


def fits(executor: CriticExecutor, batch: PPOBatch) -> bool:
    """Whether the executor's buffers are shaped for this batch's observations and targets."""
    return executor.buffers.obs.shape == tuple(batch.obs.shape)


def epochs_with_critic_in(
    executor: CriticExecutor,
    policy: GaussianPolicy,
    critic: Critic,
    optimizer: AnyAdam,
    plan: UpdatePlan,
) -> dict[str, float]:
    """`manual_epochs` with the critic's steps in `executor`'s process (the batch `fits` it)."""
    batch = plan.batch
    n = batch.obs.shape[0]
    obs_buffer, returns_buffer = executor.buffers
    np.copyto(obs_buffer[:n], batch.obs.numpy())
    np.copyto(returns_buffer[:n], batch.returns.numpy())
    pending = executor.start(run_critic_job, critic_job(critic, optimizer, plan))
    try:
        run = ManualRun(policy, None, optimizer, plan)  # the policy's steps alone
        run.policy_epochs()
        totals = run.finish()
    finally:
        result: CriticResult = pending.result()
    for p, value, (step, exp_avg, exp_avg_sq) in zip(
        critic.parameters(), result.params, result.state, strict=True
    ):
        store_adam(
            optimizer,
            p,
            torch.from_numpy(value),
            step,
            torch.from_numpy(exp_avg),
            torch.from_numpy(exp_avg_sq),
        )
    return in_metric_order(totals | result.totals)


def critic_job(critic: Critic, optimizer: AnyAdam, plan: UpdatePlan) -> CriticJob:
    orders, minibatches = plan.orders, plan.minibatches
    params = list(critic.parameters())
    states = [optimizer.state.get(p) for p in params]
    group = optimizer.param_groups[0]
    return CriticJob(
        obs_dim=critic.obs_dim,
        hidden=tuple(critic.hidden),
        params=[p.detach().numpy().copy() for p in params],
        state=None
        if not states[0]
        else [
            (float(st["step"]), st["exp_avg"].numpy().copy(), st["exp_avg_sq"].numpy().copy())
            for st in cast(list[dict[str, torch.Tensor]], states)  # all set where the first is
        ],
        adam={"lr": group["lr"], "betas": tuple(group["betas"]), "eps": group["eps"]},
        rows=int(orders[0].numel()),
        orders=[o.numpy() for o in orders],
        minibatch_size=minibatches[0].stop - minibatches[0].start,
        minibatches=len(minibatches),
        vf_coef=plan.vf_coef,
        tanh_kernel=plan.tanh_kernel,
    )


def run_critic_job(buffers: LearnerBuffers, job: CriticJob) -> CriticResult:
    """In the executor's process: the critic's steps of `ManualRun` on the shared buffers."""
    torch.set_num_threads(1)
    critic = Critic(job.obs_dim, job.hidden)
    params = list(critic.parameters())
    optimizer = Adam(params, **job.adam)
    for k, (p, value) in enumerate(zip(params, job.params, strict=True)):
        if job.state is None:
            with torch.no_grad():
                p.copy_(torch.from_numpy(value))
        else:
            step, exp_avg, exp_avg_sq = job.state[k]
            store_adam(
                optimizer, p, torch.from_numpy(value), step, torch.from_numpy(exp_avg),
                torch.from_numpy(exp_avg_sq),
            )  # fmt: skip
    unused = torch.empty(0)  # the critic's steps read only observations and targets
    batch = PPOBatch(
        obs=torch.from_numpy(buffers.obs[: job.rows]),
        actions=unused,
        logp_old=unused,
        advantages=unused,
        returns=torch.from_numpy(buffers.returns[: job.rows]),
    )
    m = job.minibatch_size
    minibatches = [slice(k * m, (k + 1) * m) for k in range(job.minibatches)]
    orders = [torch.from_numpy(o) for o in job.orders]
    steps = len(orders) * len(minibatches)
    with torch.inference_mode():
        flat = FlatAdam(params, optimizer, steps, packed=[first_linear(critic.value_net)])
        critic_step = CriticStep(critic, flat, Workspace(), m, steps, job.vf_coef, job.tanh_kernel)
        critic_epochs(critic_step, flat, batch, orders, minibatches)
        totals = critic_step.totals()
    flat.write_back(optimizer)
    return CriticResult(
        params=[p.detach().numpy() for p in params],
        state=[
            (
                float(optimizer.state[p]["step"]),
                optimizer.state[p]["exp_avg"].numpy(),
                optimizer.state[p]["exp_avg_sq"].numpy(),
            )
            for p in params
        ],
        totals=totals,
    )
