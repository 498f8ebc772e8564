"""PPO's minibatch step written out by hand: forward, gradients and Adam without autograd.

The same update as `workers.algos.update.autograd_epochs` (the readable reference, which this is
tested against) for the standard networks (`GaussianPolicy`, `Critic`: Linear-Tanh-...-Linear) and
one plain Adam (`workers.algos.adam.Adam` or `torch.optim.Adam`). Line by line, the reference's loss
and what each part here computes:

    logp  = sum_j -(a_j - mu_j)^2 / (2 var_j) - log std_j - log sqrt(2 pi)   PolicyStep (Normal.log_prob)
    ratio = exp(logp - logp_old)                                             PolicyStep
    pg    = -mean(min(ratio A, clamp(ratio, 1 - clip, 1 + clip) A))          PolicyStep, surrogate_weight
    ent   = -mean(entropy)                                                   PolicyStep (d/dlog_std = -1)
    v     = mean((V - R)^2)                                                  CriticStep
    loss  = pg + vf_coef v + entropy_coef ent; backward; Adam step           TanhMLP.backward, FlatAdam
    clip_grad_norm_(all parameters, max_grad_norm), where it is set          clip_global_norm

Gradients are backpropagated with matmuls into preallocated buffers (`workers.algos.flat_buffers`
lays them out); Adam follows torch's arithmetic (`torch/optim/adam.py`, whose single-tensor and
foreach paths agree on CPU). A step costs a few dozen torch ops instead of the hundreds autograd,
`Normal` and the optimiser dispatch.

Without gradient clipping the policy's gradient is that of pg + c * ent and the critic's that of
vf * v, and Adam is elementwise, so the two networks' steps are independent given the shuffles:
`ManualRun` can run the critic's steps apart from the policy's (`workers.algos.update_parallel` puts
them on a helper thread or in an env process), with the same results to the bit. Clipping the
gradient's global norm couples them: each step then takes both gradients, clips them together and
steps both, on one thread.

Metrics are not reduced per step: each step leaves its ratios, log-ratios, minima, log-stds and value
errors in a row of a [steps, ...] table, and the means are taken once at the end.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import cast

import torch
from torch import nn

from workers.algos.adam import Adam, AnyAdam
from workers.algos.batch import PPOBatch, UpdatePlan
from workers.algos.flat_buffers import FlatAdam, ShuffledBatch, Workspace, first_linear, scalar
from workers.algos.networks import Critic, GaussianPolicy, in_place_tanh
from workers.algos.policy_spec import Supports, UnsupportedPolicyError

LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))
"""The constant Normal.log_prob subtracts per action dimension."""
ENTROPY_CONST = 0.5 + 0.5 * math.log(2 * math.pi)
"""Normal.entropy is this plus log(std), per action dimension."""
METRIC_ORDER = ("policy_loss", "approx_kl", "clip_fraction", "value_loss", "entropy")
"""The reference's order: policy_loss's metrics, then value_loss's, then entropy_bonus's."""

SUPPORTS = Supports("the manual update", activations=("tanh",), min_hidden_layers=1)
"""the policies `PolicyStep` computes (with the structural checks of `supports`)"""

_tanh_backward = torch.ops.aten.tanh_backward.grad_input  # grad * (1 - tanh^2), as autograd's
CLIP_EPS = 1e-6
"""What torch's clip_grad_norm_ adds to the norm before dividing by it."""


def clip_global_norm(grads: Sequence[torch.Tensor], max_norm: float) -> torch.Tensor:
    """Scale `grads` in place so that their global L2 norm is at most `max_norm`, as torch's
    `clip_grad_norm_` does (the norm of the per-buffer norms, coefficient max_norm / (norm + 1e-6)
    capped at 1); returns the norm before. The flat buffers' zero padding adds nothing to it."""
    norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
    coef = torch.clamp(max_norm / (norm + CLIP_EPS), max=1.0)
    for g in grads:
        g.mul_(coef)
    return norm


def tanh_linears(mlp: nn.Module) -> list[nn.Linear] | None:
    """The Linear layers of a `Sequential` Linear, Tanh, ..., Linear with at least one Tanh (biases
    on), else None."""
    if type(mlp) is not nn.Sequential or len(mlp) % 2 != 1:
        return None
    layers = list(mlp)
    linears = layers[0::2]
    if any(type(m) is not nn.Tanh for m in layers[1::2]):
        return None
    if any(type(m) is not nn.Linear or m.bias is None for m in linears):
        return None
    if len(linears) < 2 or any(a.out_features != b.in_features for a, b in itertools.pairwise(linears)):
        return None
    return cast(list[nn.Linear], linears)


def supports(
    policy: GaussianPolicy, critic: Critic | None, optimizer: Adam | torch.optim.Optimizer, batch: PPOBatch
) -> bool:
    """Whether `ManualRun` computes what the autograd update would: one plain Adam (no weight
    decay, amsgrad, maximize, capturable, differentiable, fused; float hyperparameters) over exactly
    the policy's and the critic's parameters (the policy's alone when `critic` is None), the standard
    tanh-MLP networks, float32 CPU tensors, and Adam state either absent or left by steps that all
    these parameters took together."""
    if type(optimizer) not in (Adam, torch.optim.Adam) or len(optimizer.param_groups) != 1:
        return False
    group = optimizer.param_groups[0]
    flags = ("amsgrad", "maximize", "capturable", "differentiable", "fused", "decoupled_weight_decay")
    if group["weight_decay"] != 0 or any(group.get(flag) for flag in flags):
        return False
    if not all(isinstance(v, float | int) for v in (group["lr"], group["eps"], *group["betas"])):
        return False
    if type(policy) is not GaussianPolicy or tanh_linears(policy.mean_net) is None:
        return False
    try:
        if not SUPPORTS.covers(policy.spec):
            return False
    except UnsupportedPolicyError:
        return False
    if critic is not None:
        linears = tanh_linears(critic.value_net)
        if type(critic) is not Critic or linears is None or linears[-1].out_features != 1:
            return False
    params = [*policy.parameters(), *(critic.parameters() if critic is not None else ())]
    ids = [id(p) for p in params]
    if len(set(ids)) != len(ids) or sorted(ids) != sorted(id(p) for p in group["params"]):
        return False
    if any(p.dtype != torch.float32 or p.device.type != "cpu" or not p.requires_grad for p in params):
        return False
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in batch):
        return False
    if torch.get_default_dtype() != torch.float32:  # the buffers here, and torch Adam's `step`
        return False
    states = [optimizer.state.get(p) for p in params]
    if not any(states):
        return True
    known = [s for s in states if s]
    if len(known) != len(states) or not all(set(s) == {"step", "exp_avg", "exp_avg_sq"} for s in known):
        return False
    return len({float(s["step"]) for s in known}) == 1 and all(
        s["exp_avg"].shape == p.shape == s["exp_avg_sq"].shape for s, p in zip(known, params, strict=True)
    )


class TanhMLP:
    """Forward and backward of Linear-Tanh-...-Linear (at least one hidden layer) on m = `rows`
    inputs, its parameters in a `FlatAdam` that packs the first layer.

    `forward(x)`: x [m, in + 1], the inputs with a ones column appended -> the output, [out, m] with
    `transposed_out` (a thin output, the policy mean's few action dimensions, is cheaper as W h^T)
    else [m, out]; the hidden activations [m, h_k] stay in `workspace`. `backward(x)`: from
    dLoss/d(output) in `d_out` (laid out as the output) to the parameters' gradients in the flat
    `grad` buffer. The backward pass overwrites the activations with the pre-activation gradients,
    so each backward needs the forward before it.
    """

    def __init__(
        self,
        linears: Sequence[nn.Linear],
        flat: FlatAdam,
        workspace: Workspace,
        rows: int,
        transposed_out: bool,
        tanh_kernel: str = "torch",
    ) -> None:
        first, rest = linears[0], linears[1:]
        self.first = flat.block(flat.value, first)  # [in + 1, h_0]
        self.first_grad = flat.block(flat.grad, first)
        self.weights = [flat.view(flat.value, m.weight) for m in rest]
        self.weights_t = [w.t() for w in self.weights]
        self.biases = [flat.view(flat.value, m.bias) for m in rest]
        self.weight_grads = [flat.view(flat.grad, m.weight) for m in rest]
        self.bias_grads = [flat.view(flat.grad, m.bias) for m in rest]
        widths = [m.out_features for m in linears[:-1]]
        self.hidden = [workspace.get("hidden", k, (rows, w)) for k, w in enumerate(widths)]
        self.hidden_t = [h.t() for h in self.hidden]
        self.scratch = [workspace.get("scratch", (rows, w)) for w in widths]
        self.transposed_out = transposed_out
        out_dim = linears[-1].out_features
        self.out = torch.empty((out_dim, rows) if transposed_out else (rows, out_dim))
        self.d_out = torch.empty_like(self.out)
        self._d_out_t = self.d_out.t()
        if transposed_out:
            self.biases[-1] = self.biases[-1].unsqueeze(1)
        tanhs = [in_place_tanh(h, tanh_kernel) for h in self.hidden]  # each hidden buffer's, in place
        self._first_tanh = tanhs[0]
        self._hidden_layers = list(
            zip(self.weights_t[:-1], self.biases[:-1], self.hidden[1:], tanhs[1:], strict=True)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.mm(x, self.first, out=self.hidden[0])
        self._first_tanh()
        for w_t, b, out, tanh in self._hidden_layers:
            h = torch.addmm(b, h, w_t, out=out)
            tanh()
        if self.transposed_out:
            return torch.addmm(self.biases[-1], self.weights[-1], self.hidden_t[-1], out=self.out)
        return torch.addmm(self.biases[-1], h, self.weights_t[-1], out=self.out)

    def backward(self, x: torch.Tensor) -> None:
        if self.transposed_out:  # d_out [out, m]
            torch.mm(self.d_out, self.hidden[-1], out=self.weight_grads[-1])
            torch.sum(self.d_out, 1, out=self.bias_grads[-1])
            g = torch.mm(self._d_out_t, self.weights[-1], out=self.scratch[-1])
        else:
            torch.mm(self._d_out_t, self.hidden[-1], out=self.weight_grads[-1])
            torch.sum(self.d_out, 0, out=self.bias_grads[-1])
            g = torch.mm(self.d_out, self.weights[-1], out=self.scratch[-1])
        # g: dLoss/d(hidden k); d(pre-activation k) = g * (1 - hidden_k^2) goes into hidden k's
        # buffer, whose last use that is
        for k in range(len(self.hidden) - 1, 0, -1):
            d_pre = _tanh_backward(g, self.hidden[k], grad_input=self.hidden[k])
            torch.mm(self.hidden_t[k], self.hidden[k - 1], out=self.weight_grads[k - 1])
            torch.sum(d_pre, 0, out=self.bias_grads[k - 1])
            g = torch.mm(d_pre, self.weights[k - 1], out=self.scratch[k - 1])
        _tanh_backward(g, self.hidden[0], grad_input=self.hidden[0])
        torch.mm(x.t(), self.hidden[0], out=self.first_grad)  # the bias's gradient in the last row


def surrogate_weight(
    surrogate: torch.Tensor,
    clipped: torch.Tensor,
    clamped: torch.Tensor,
    ratio: torch.Tensor,
    *,
    out: torch.Tensor,
    scratch: torch.Tensor,
) -> torch.Tensor:
    """2w - 1 for w = d min(ratio A, clamp(ratio) A) / d(ratio A) as autograd has it; all [m].

    torch.minimum's gradient goes to the smaller side, half to each at a tie; torch.clamp's passes
    where lo <= ratio <= hi, bounds included. Inside the bounds clamped == ratio, the two sides tie
    and both halves arrive: w = 1. Outside, w = 1, 1/2 or 0 as surrogate <, == or > clipped. So
    2w - 1 = [clamped == ratio] - sign(surrogate - clipped), in `out` (`scratch` is clobbered).
    """
    sign = torch.sub(surrogate, clipped, out=scratch).sign_()
    return torch.eq(clamped, ratio, out=out).sub_(sign)


class PolicyStep:
    """The policy's part of a minibatch step: gradients of the clipped surrogate and entropy bonus.

    `step(obs [m, obs_dim + 1] (ones column appended), actions_t [act_dim, m], logp_old [m],
    advantages [m], i)` writes the gradients into `flat.grad`, and step i's ratio [m], log-ratio [m],
    min(surrogate, clipped) [m] and log std [act_dim] into row i of the metric tables. `logp_old`
    comes with `act_dim * LOG_SQRT_2PI` added.
    """

    def __init__(
        self,
        policy: GaussianPolicy,
        flat: FlatAdam,
        workspace: Workspace,
        rows: int,
        steps: int,
        clip: float,
        entropy_coef: float,
        tanh_kernel: str = "torch",
    ) -> None:
        linears = tanh_linears(policy.mean_net)
        assert linears is not None
        self.mlp = TanhMLP(linears, flat, workspace, rows, transposed_out=True, tanh_kernel=tanh_kernel)
        self.log_std = flat.view(flat.value, policy.log_std)
        self.log_std_grad = flat.view(flat.grad, policy.log_std)
        self.lo, self.hi = 1.0 - clip, 1.0 + clip
        self.entropy_coef = scalar(entropy_coef) if entropy_coef else None
        self._one = scalar(1.0)
        self._d_min = scalar(-0.5 / rows)  # d(-mean)/d(min) is -1/m; the weight below is doubled
        act_dim = policy.act_dim
        self.ratio, self.log_ratio, self.minimum = (torch.empty(steps, rows) for _ in range(3))
        self.log_scale = torch.empty(steps, act_dim)
        self._ratio_rows, self._log_ratio_rows, self._minimum_rows, self._log_scale_rows = (
            t.unbind(0) for t in (self.ratio, self.log_ratio, self.minimum, self.log_scale)
        )
        self.std, self.var = torch.empty(act_dim), torch.empty(act_dim)
        self._var_col = self.var.unsqueeze(1)
        self.diff, self.sq = torch.empty(act_dim, rows), torch.empty(act_dim, rows)
        # z_j^2 rows and a row of -1, against a vector of -1/2 and sum_j log std_j: one matvec gives
        # sum_j (-z_j^2 / 2 - log std_j)
        self._z_sq_and_ones = torch.full((act_dim + 1, rows), -1.0)
        self.z_sq = self._z_sq_and_ones[:act_dim]
        self._z_sq_and_ones_t = self._z_sq_and_ones.t()
        self._halves_and_log_norm = torch.full((act_dim + 1,), -0.5)
        self._log_norm = self._halves_and_log_norm[act_dim]
        self.surrogate, self.clamped, self.clipped, self.sign, self.weight, self.half_d, self.d_logp = (
            torch.empty(rows) for _ in range(7)
        )
        self._d_logp_row = self.d_logp.unsqueeze(0)

    def step(
        self,
        obs: torch.Tensor,
        actions_t: torch.Tensor,
        logp_old: torch.Tensor,
        advantages: torch.Tensor,
        i: int,
    ) -> None:
        mean_t = self.mlp.forward(obs)  # [act_dim, m]
        std = torch.exp(self.log_std, out=self.std)
        torch.mul(std, std, out=self.var)
        log_scale = torch.log(std, out=self._log_scale_rows[i])  # log(exp(log_std)), as Normal's
        torch.sum(log_scale, 0, out=self._log_norm)

        diff = torch.sub(actions_t, mean_t, out=self.diff)
        z_sq = torch.div(torch.mul(diff, diff, out=self.sq), self._var_col, out=self.z_sq)
        # logp - logp_old = sum_j (-z_j^2 / 2 - log std_j - log sqrt(2 pi)) - logp_old, where z_j^2 / 2
        # is Normal's (a_j - mean_j)^2 / (2 var_j) to the bit (halving is exact)
        log_ratio = torch.addmv(
            logp_old, self._z_sq_and_ones_t, self._halves_and_log_norm, beta=-1, out=self._log_ratio_rows[i]
        )
        ratio = torch.exp(log_ratio, out=self._ratio_rows[i])
        surrogate = torch.mul(ratio, advantages, out=self.surrogate)
        clamped = torch.clamp(ratio, self.lo, self.hi, out=self.clamped)
        clipped = torch.mul(clamped, advantages, out=self.clipped)
        torch.minimum(surrogate, clipped, out=self._minimum_rows[i])

        # dLoss/dlogp = -1/m * w * A * ratio (exp' = ratio) = half_d * 2w
        weight = surrogate_weight(surrogate, clipped, clamped, ratio, out=self.weight, scratch=self.sign)
        half_d = torch.mul(surrogate, self._d_min, out=self.half_d)
        d_logp = torch.addcmul(half_d, half_d, weight, out=self.d_logp)

        # dlogp/dmean_j = (a_j - mean_j) / var_j; dlogp/dlog_std_j = z_j^2 - 1
        torch.div(self._d_logp_row, self._var_col, out=self.mlp.d_out).mul_(diff)
        self.mlp.backward(obs)
        torch.mv(z_sq.sub_(self._one), d_logp, out=self.log_std_grad)
        if self.entropy_coef is not None:
            self.log_std_grad.sub_(self.entropy_coef)  # d(-c mean entropy)/dlog_std = -c

    def totals(self, clip: float) -> dict[str, float]:
        """Sums over the steps of the per-step means, as `losses.policy_loss` and `entropy_bonus`
        report them."""
        minus_one = self.ratio - 1.0
        per_step = {
            "policy_loss": -self.minimum.mean(1),
            "approx_kl": (minus_one - self.log_ratio).mean(1),
            "clip_fraction": (minus_one.abs() > clip).to(torch.float32).mean(1),
            "entropy": (self.log_scale + ENTROPY_CONST).sum(1),
        }
        return {key: float(value.to(torch.float64).sum()) for key, value in per_step.items()}


class CriticStep:
    """The critic's part of a minibatch step: gradients of vf_coef * mean((V - R)^2).

    `step(obs [m, obs_dim + 1] (ones column appended), returns [m], i)` writes the gradients into
    `flat.grad` and V - R into row i of the metric table.
    """

    def __init__(
        self,
        critic: Critic,
        flat: FlatAdam,
        workspace: Workspace,
        rows: int,
        steps: int,
        vf_coef: float,
        tanh_kernel: str = "torch",
    ) -> None:
        linears = tanh_linears(critic.value_net)
        assert linears is not None
        self.mlp = TanhMLP(linears, flat, workspace, rows, transposed_out=False, tanh_kernel=tanh_kernel)
        self.scale = scalar(2.0 * vf_coef / rows)  # d(vf mean(e^2))/de, as autograd's vf / m * 2e
        self.error = torch.empty(steps, rows)
        self._error_rows = self.error.unbind(0)
        self._values = self.mlp.out.view(rows)
        self._d_values = self.mlp.d_out.view(rows)

    def step(self, obs: torch.Tensor, returns: torch.Tensor, i: int) -> None:
        self.mlp.forward(obs)
        torch.mul(torch.sub(self._values, returns, out=self._error_rows[i]), self.scale, out=self._d_values)
        self.mlp.backward(obs)

    def totals(self) -> dict[str, float]:
        return {"value_loss": float(self.error.square().mean(1).to(torch.float64).sum())}


def critic_epochs(
    step: CriticStep,
    flat: FlatAdam,
    batch: PPOBatch,
    orders: Sequence[torch.Tensor],
    minibatches: Sequence[slice],
) -> None:
    """The critic's steps alone, over the shuffles of `orders`."""
    shuffled = ShuffledBatch(batch, batch.advantages, ["obs", "returns"], minibatches)
    i = 0
    for order in orders:
        shuffled.gather(order)
        for obs, returns in shuffled.views:
            step.step(obs, returns, i)
            flat.step()
            i += 1


class ManualRun:
    """One update by the hand-written steps, for a case `supports` accepts.

    Built from the `UpdatePlan` that `autograd_epochs` takes (its minibatches of one common length
    m). `policy_epochs()` runs the policy's steps, and the critic's interleaved with them unless
    `critic_apart`: then `critic_epochs()` runs the critic's, on its own workspace and shuffled
    copies, wherever the caller likes (another thread) at the same time. `finish()` copies parameters
    and Adam state back into the networks and the optimizer, and returns the sums over the steps of
    the per-step metrics.
    """

    def __init__(
        self,
        policy: GaussianPolicy,
        critic: Critic | None,
        optimizer: AnyAdam,
        plan: UpdatePlan,
        *,
        critic_apart: bool = False,
    ) -> None:
        self.optimizer, self.plan = optimizer, plan
        self.steps = plan.steps
        minibatches = plan.minibatches
        rows = minibatches[0].stop - minibatches[0].start if minibatches else 0
        self.critic_apart = critic is not None and critic_apart
        if self.critic_apart and plan.max_grad_norm is not None:
            raise ValueError(
                "a clipped update steps policy and critic together: it cannot run the critic apart"
            )
        self.policy_step: PolicyStep | None = None
        self.critic_step: CriticStep | None = None
        self.flats: list[FlatAdam] = []
        if self.steps == 0:
            return
        # Inference mode spares each op autograd's bookkeeping (~6%); what it creates is internal, and
        # the write-back into the parameters and the optimizer state happens outside it.
        with torch.inference_mode():
            self.flats.append(
                FlatAdam(list(policy.parameters()), optimizer, self.steps, [first_linear(policy.mean_net)])
            )
            workspace = Workspace()
            self.policy_step = PolicyStep(
                policy,
                self.flats[0],
                workspace,
                rows,
                self.steps,
                plan.clip,
                plan.entropy_coef,
                plan.tanh_kernel,
            )
            if critic is not None:
                flat = FlatAdam(
                    list(critic.parameters()), optimizer, self.steps, [first_linear(critic.value_net)]
                )
                self.flats.append(flat)
                critic_workspace = Workspace() if self.critic_apart else workspace
                self.critic_step = CriticStep(
                    critic, flat, critic_workspace, rows, self.steps, plan.vf_coef, plan.tanh_kernel
                )
            fields = ["obs", "actions", "logp_old", "advantages"]
            if critic is not None and not self.critic_apart:
                fields.append("returns")
            self.shuffled = ShuffledBatch(
                plan.batch, plan.advantages, fields, minibatches, policy.act_dim * LOG_SQRT_2PI
            )

    def policy_epochs(self) -> None:
        if self.policy_step is None:
            return
        policy_step, critic_step = self.policy_step, self.critic_step
        max_grad_norm = self.plan.max_grad_norm
        stepped = self.flats[:1] if self.critic_apart else self.flats  # the networks stepped here
        grads = [flat.grad for flat in stepped]
        with torch.inference_mode():
            i = 0
            for order in self.plan.orders:
                self.shuffled.gather(order)
                for obs, actions, logp_old, adv, *returns in self.shuffled.views:
                    policy_step.step(obs, actions, logp_old, adv, i)
                    if returns:
                        critic_step.step(obs, returns[0], i)  # type: ignore[union-attr]
                    if max_grad_norm is not None:
                        clip_global_norm(grads, max_grad_norm)
                    for flat in stepped:
                        flat.step()
                    i += 1

    def critic_epochs(self) -> None:
        """The critic's steps, where it is `critic_apart` (thread-safe against `policy_epochs`)."""
        if self.critic_step is None or not self.critic_apart:
            return
        with torch.inference_mode():  # thread-local
            plan = self.plan
            critic_epochs(self.critic_step, self.flats[1], plan.batch, plan.orders, plan.minibatches)

    def finish(self) -> dict[str, float]:
        if self.policy_step is None:
            return {}
        with torch.inference_mode():
            totals = self.policy_step.totals(self.plan.clip)
            if self.critic_step is not None:
                totals |= self.critic_step.totals()
        for flat in self.flats:
            flat.write_back(self.optimizer)
        return in_metric_order(totals)


def manual_epochs(
    policy: GaussianPolicy,
    critic: Critic | None,
    optimizer: AnyAdam,
    plan: UpdatePlan,
) -> dict[str, float]:
    """`autograd_epochs`' update by the hand-written steps, on this thread alone."""
    run = ManualRun(policy, critic, optimizer, plan)
    run.policy_epochs()
    return run.finish()


def mean_actions(policy: GaussianPolicy, obs: torch.Tensor) -> torch.Tensor:
    """The manual update's forward pass (`TanhMLP`, as `PolicyStep` runs it): the mean actions
    [m, act_dim] of obs [m, obs_dim], to hold against the reference."""
    SUPPORTS.check(policy.spec)
    linears = tanh_linears(policy.mean_net)
    if linears is None:
        raise UnsupportedPolicyError(f"the manual update does not run {policy.mean_net}")
    params = list(policy.parameters())
    m, obs_dim = obs.shape
    with torch.inference_mode():
        flat = FlatAdam(params, Adam(params, lr=0.0), 1, [first_linear(policy.mean_net)])
        mlp = TanhMLP(linears, flat, Workspace(), m, transposed_out=True)
        x = torch.ones(m, obs_dim + 1)
        x[:, :obs_dim] = obs
        return mlp.forward(x).t().clone()


def in_metric_order(totals: dict[str, float]) -> dict[str, float]:
    return {key: totals[key] for key in METRIC_ORDER if key in totals}
