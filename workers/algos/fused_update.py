"""PPO's minibatch step written out by hand: forward, gradients and Adam without autograd.

The same algorithm as `ppo._joint_epochs` (the autograd reference) for the standard networks
(`GaussianPolicy`, `Critic`: Linear-Tanh-...-Linear) and one plain `torch.optim.Adam`:

    logp  = sum_j -(a_j - mu_j)^2 / (2 var_j) - log std_j - log sqrt(2 pi)     (Normal.log_prob)
    ratio = exp(logp - logp_old)
    loss  = -mean(min(ratio A, clamp(ratio, 1 - clip, 1 + clip) A))
            + vf_coef mean((V - R)^2) - entropy_coef mean(entropy)

Gradients are backpropagated with matmuls into preallocated buffers; Adam follows torch's arithmetic
(`torch/optim/adam.py`, whose single-tensor and foreach paths agree on CPU). A step costs a few dozen
torch ops instead of the hundreds autograd, `Normal` and the optimiser dispatch.

Each update copies the parameters into one flat buffer, with flat gradient and Adam-moment buffers
beside it, so that Adam is a handful of ops per step; at the end the values are copied back into the
very same parameter tensors and `optimizer.state[p]` tensors (`step`, `exp_avg`, `exp_avg_sq`,
created as torch's Adam creates them on a first step). Snapshots and resume therefore see exactly
what torch's Adam leaves, and any update may take either path.

Without gradient clipping the policy's gradient is that of pg + c * ent and the critic's that of
vf * v, and Adam is elementwise, so the two networks' steps are independent given the shuffles. Each
network has its own flat buffers, and with a second CPU the critic's steps run on a helper thread
(torch releases the GIL inside its ops); `bench/update_speed.py` measures both ways.

Metrics are not reduced per step: each step leaves its ratios, log-ratios, minima, log-stds and value
errors in a row of a [steps, ...] table, and the means are taken once at the end.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np
import torch
from torch import nn

from workers.algos.networks import Critic, GaussianPolicy

if TYPE_CHECKING:
    from workers.algos.ppo import PPOBatch

LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))
"""The constant Normal.log_prob subtracts per action dimension."""
ENTROPY_CONST = 0.5 + 0.5 * math.log(2 * math.pi)
"""Normal.entropy is this plus log(std), per action dimension."""

ALIGN = 16
"""Each parameter's slice of a flat buffer starts at a multiple of this many floats (64 bytes)."""

_tanh_backward = torch.ops.aten.tanh_backward.grad_input  # grad * (1 - tanh^2), as autograd's


def _scalar(value: float) -> torch.Tensor:
    """A 0-dim float32 tensor: as an operand it gives the same result as the Python float (which torch
    casts to float32 anyway), without the per-op cast."""
    return torch.tensor(value, dtype=torch.float32)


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
    return linears


def supports(
    policy: GaussianPolicy, critic: Critic | None, optimizer: torch.optim.Optimizer, batch: PPOBatch
) -> bool:
    """Whether `fused_epochs` computes what the autograd update would: one plain Adam (no weight
    decay, amsgrad, maximize, capturable, differentiable, fused; float hyperparameters) over exactly
    the policy's and the critic's parameters (the policy's alone when `critic` is None), the standard
    tanh-MLP networks, float32 CPU tensors, and Adam state either absent or left by steps that all
    these parameters took together."""
    if type(optimizer) is not torch.optim.Adam or len(optimizer.param_groups) != 1:
        return False
    group = optimizer.param_groups[0]
    flags = ("amsgrad", "maximize", "capturable", "differentiable", "fused", "decoupled_weight_decay")
    if group["weight_decay"] != 0 or any(group.get(flag) for flag in flags):
        return False
    if not all(isinstance(v, float | int) for v in (group["lr"], group["eps"], *group["betas"])):
        return False
    if type(policy) is not GaussianPolicy or tanh_linears(policy.mean_net) is None:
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
    if not all(s and set(s) == {"step", "exp_avg", "exp_avg_sq"} for s in states):
        return False
    return len({float(s["step"]) for s in states}) == 1 and all(
        s["exp_avg"].shape == p.shape == s["exp_avg_sq"].shape for s, p in zip(states, params, strict=True)
    )


class FlatAdam:
    """Parameters copied into one flat float32 buffer `value` [P], with `grad`, `exp_avg` and
    `exp_avg_sq` buffers laid out alike, for `steps` Adam steps.

    Each parameter is a contiguous slice, except the weight and bias of each Linear in `packed`:
    those share one [in + 1, out] block, the transposed weight with the bias as its last row, so that
    a ones column appended to the layer's input gives the bias term in the weight's matmul and the
    bias's gradient in the weight's (this orientation also makes the thin first layers' matmuls
    faster). `view(buffer, p)` is parameter p's part of one of the buffers, shaped like p;
    `block(buffer, linear)` a packed layer's block. `step()` is one step of torch's Adam over the
    whole buffer; `write_back` copies values and moments into the parameters and `optimizer.state`
    after the last step.
    """

    def __init__(
        self,
        params: Sequence[nn.Parameter],
        optimizer: torch.optim.Adam,
        steps: int,
        packed: Sequence[nn.Linear] = (),
    ) -> None:
        self.params = list(params)
        packed_of = {id(p): m for m in packed for p in (m.weight, m.bias)}
        self._blocks: dict[int, tuple[int, int, int]] = {}  # id(linear) -> offset, in + 1, out
        self._slices: dict[int, tuple[int, int]] = {}  # id(p) -> offset, numel
        offset = 0
        for p in self.params:
            offset = -(-offset // ALIGN) * ALIGN
            linear = packed_of.get(id(p))
            if linear is None:
                self._slices[id(p)] = (offset, p.numel())
                offset += p.numel()
            elif id(linear) not in self._blocks:
                self._blocks[id(linear)] = (offset, linear.in_features + 1, linear.out_features)
                offset += linear.out_features * (linear.in_features + 1)
        # the gaps stay 0 in every buffer: their gradient is 0, so Adam leaves them 0
        self._packed_of = packed_of
        self.value, self.grad, self.exp_avg, self.exp_avg_sq = (torch.zeros(offset) for _ in range(4))
        self._denom = torch.empty(offset)
        states = [optimizer.state.get(p) for p in self.params]
        self.steps = float(states[0]["step"]) if states[0] else 0.0
        with torch.no_grad():
            for p, state in zip(self.params, states, strict=True):
                self.view(self.value, p).copy_(p)
                if state:
                    self.view(self.exp_avg, p).copy_(state["exp_avg"])
                    self.view(self.exp_avg_sq, p).copy_(state["exp_avg_sq"])
        group = optimizer.param_groups[0]
        self.lr, self.eps = group["lr"], group["eps"]
        self.beta1, self.beta2 = group["betas"]
        self._beta2, self._eps = _scalar(self.beta2), _scalar(self.eps)
        # torch's sqrt(1 - beta2^t) for the coming steps t, each as the float32 it becomes in the op
        self._bias_correction2_sqrt = torch.tensor(
            [(1 - self.beta2 ** (self.steps + k)) ** 0.5 for k in range(1, steps + 1)], dtype=torch.float32
        ).unbind(0)
        self._taken = 0

    def view(self, buffer: torch.Tensor, p: nn.Parameter) -> torch.Tensor:
        linear = self._packed_of.get(id(p))
        if linear is None:
            offset, numel = self._slices[id(p)]
            return buffer[offset : offset + numel].view(p.shape)
        block = self.block(buffer, linear)
        return block[:-1].t() if p is linear.weight else block[-1]

    def block(self, buffer: torch.Tensor, linear: nn.Linear) -> torch.Tensor:
        offset, rows, cols = self._blocks[id(linear)]
        return buffer[offset : offset + rows * cols].view(rows, cols)

    def step(self) -> None:
        """One Adam step from `grad`, with torch's scalars and order of operations."""
        bias_correction2_sqrt = self._bias_correction2_sqrt[self._taken]
        self._taken += 1
        self.steps += 1
        step_size = (self.lr / (1 - self.beta1**self.steps)) * -1
        self.exp_avg.lerp_(self.grad, 1 - self.beta1)
        self.exp_avg_sq.mul_(self._beta2).addcmul_(self.grad, self.grad, value=1 - self.beta2)
        denom = torch.sqrt(self.exp_avg_sq, out=self._denom)
        torch.addcdiv(self._eps, denom, bias_correction2_sqrt, out=denom)  # sqrt / bc2 + eps, to the bit
        self.value.addcdiv_(self.exp_avg, denom, value=step_size)

    def write_back(self, optimizer: torch.optim.Adam) -> None:
        for p in self.params:
            store_adam(
                optimizer, p, self.view(self.value, p), self.steps,
                self.view(self.exp_avg, p), self.view(self.exp_avg_sq, p),
            )  # fmt: skip


def store_adam(
    optimizer: torch.optim.Adam,
    p: nn.Parameter,
    value: torch.Tensor,
    steps: float,
    exp_avg: torch.Tensor,
    exp_avg_sq: torch.Tensor,
) -> None:
    """Parameter p's value and its Adam state, into p and the very tensors of `optimizer.state[p]`
    (created as torch's Adam creates them where p has none yet)."""
    with torch.no_grad():
        p.copy_(value)
        state = optimizer.state[p]
        if state:
            state["step"].fill_(steps)
            state["exp_avg"].copy_(exp_avg)
            state["exp_avg_sq"].copy_(exp_avg_sq)
        else:
            state["step"] = torch.tensor(steps, dtype=torch.float32)
            for key, moment in (("exp_avg", exp_avg), ("exp_avg_sq", exp_avg_sq)):
                state[key] = torch.zeros_like(p, memory_format=torch.preserve_format).copy_(moment)


class Workspace:
    """Activation buffers shared by networks whose steps run one after the other, so that the
    policy's and the critic's passes reuse the same cache-resident memory."""

    def __init__(self) -> None:
        self._buffers: dict[tuple, torch.Tensor] = {}

    def get(self, *key: object) -> torch.Tensor:
        """The buffer for `key`, whose last element is its shape."""
        buffer = self._buffers.get(key)
        if buffer is None:
            buffer = self._buffers[key] = torch.empty(key[-1])
        return buffer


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
        self._hidden_layers = list(zip(self.weights_t[:-1], self.biases[:-1], self.hidden[1:], strict=True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.mm(x, self.first, out=self.hidden[0]).tanh_()
        for w_t, b, out in self._hidden_layers:
            h = torch.addmm(b, h, w_t, out=out).tanh_()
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
    ) -> None:
        linears = tanh_linears(policy.mean_net)
        assert linears is not None
        self.mlp = TanhMLP(linears, flat, workspace, rows, transposed_out=True)
        self.log_std = flat.view(flat.value, policy.log_std)
        self.log_std_grad = flat.view(flat.grad, policy.log_std)
        self.lo, self.hi = 1.0 - clip, 1.0 + clip
        self.entropy_coef = _scalar(entropy_coef) if entropy_coef else None
        self._one = _scalar(1.0)
        self._d_min = _scalar(-0.5 / rows)  # d(-mean)/d(min) is -1/m; the weight below is doubled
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
        self, critic: Critic, flat: FlatAdam, workspace: Workspace, rows: int, steps: int, vf_coef: float
    ) -> None:
        linears = tanh_linears(critic.value_net)
        assert linears is not None
        self.mlp = TanhMLP(linears, flat, workspace, rows, transposed_out=False)
        self.scale = _scalar(2.0 * vf_coef / rows)  # d(vf mean(e^2))/de, as autograd's vf / m * 2e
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


class ShuffledBatch:
    """Per-epoch shuffled copies of some of a batch's tensors, and their minibatch views.

    `fields` among: obs (copied into [B, obs_dim + 1], a ones column appended), actions (transposed,
    [act_dim, B]), logp_old (+ act_dim * LOG_SQRT_2PI, as `PolicyStep` takes it), advantages, returns.
    `gather(order)` fills the copies in that order; `views[k]` are minibatch k's views, one per field.
    """

    def __init__(
        self,
        batch: PPOBatch,
        advantages: torch.Tensor,
        fields: Sequence[str],
        minibatches: Sequence[slice],
    ) -> None:
        n, obs_dim = batch.obs.shape
        act_dim = batch.actions.shape[1] if "actions" in fields else 0
        sources = {"logp_old": batch.logp_old, "advantages": advantages, "returns": batch.returns}
        copies: dict[str, torch.Tensor] = {}
        self._gathers: list[tuple[torch.Tensor, int, torch.Tensor]] = []  # source, dim, into
        for field in fields:
            if field == "obs":
                copies[field] = torch.ones(n, obs_dim + 1)  # the ones column feeds the first layers' biases
                self._gathers.append((batch.obs, 0, copies[field][:, :obs_dim]))
            elif field == "actions":
                copies[field] = torch.empty(act_dim, n)
                self._gathers.append((batch.actions.t().contiguous(), 1, copies[field]))
            else:
                copies[field] = torch.empty(n)
                self._gathers.append((sources[field], 0, copies[field]))
        self._logp_old = copies.get("logp_old")
        self._log_sqrt_2pi_sum = _scalar(act_dim * LOG_SQRT_2PI)
        self.views = [
            tuple(copies[f][:, mb] if f == "actions" else copies[f][mb] for f in fields) for mb in minibatches
        ]

    def gather(self, order: torch.Tensor) -> None:
        for source, dim, target in self._gathers:
            torch.index_select(source, dim, order, out=target)
        if self._logp_old is not None:
            self._logp_old.add_(self._log_sqrt_2pi_sum)


def fused_epochs(
    policy: GaussianPolicy,
    critic: Critic | None,
    optimizer: torch.optim.Adam,
    batch: PPOBatch,
    advantages: torch.Tensor,
    orders: Sequence[torch.Tensor],
    minibatches: Sequence[slice],
    clip: float,
    entropy_coef: float,
    vf_coef: float,
    *,
    threads: int = 1,
    beside: Beside | None = None,
) -> dict[str, float]:
    """The update of `ppo._joint_epochs` for a case `supports` accepts; returns the sums over the
    minibatch steps of the per-step metrics. `advantages` [B] are already standardised; each order
    is a permutation of range(B), each minibatch a slice of it of one common length m.

    With a critic, its steps run beside the policy's: in an env process of `beside` (the VecEnv the
    rollout came from, whose envs are idle during the update) where it has one, else on a helper
    thread if `threads` >= 2. Each way has its own workspace and shuffled copies, and the results are
    the same to the bit whichever runs.
    """
    steps = len(orders) * len(minibatches)
    if steps == 0:
        return {}
    rows = minibatches[0].stop - minibatches[0].start
    if critic is not None and beside is not None:
        buffers = beside.learner_buffers()
        if buffers is not None and buffers[0].shape == tuple(batch.obs.shape):
            return _epochs_with_critic_beside(
                policy, critic, optimizer, batch, advantages, orders, minibatches, clip, entropy_coef,
                vf_coef, beside, buffers,
            )  # fmt: skip
    parallel = critic is not None and threads >= 2
    # Inference mode spares each op autograd's bookkeeping (~6%); what it creates is internal, and
    # the write-back into the parameters and the optimizer state happens outside it.
    with torch.inference_mode():
        flats = [FlatAdam(list(policy.parameters()), optimizer, steps, packed=[policy.mean_net[0]])]
        workspace = Workspace()
        policy_step = PolicyStep(policy, flats[0], workspace, rows, steps, clip, entropy_coef)
        critic_step = None
        if critic is not None:
            flats.append(FlatAdam(list(critic.parameters()), optimizer, steps, packed=[critic.value_net[0]]))
            critic_workspace = Workspace() if parallel else workspace
            critic_step = CriticStep(critic, flats[1], critic_workspace, rows, steps, vf_coef)
        policy_fields = ["obs", "actions", "logp_old", "advantages"]
        if critic is not None and not parallel:
            policy_fields.append("returns")
        shuffled = ShuffledBatch(batch, advantages, policy_fields, minibatches)

    def policy_epochs() -> None:
        i = 0
        for order in orders:
            shuffled.gather(order)
            for obs, actions, logp_old, adv, *returns in shuffled.views:
                policy_step.step(obs, actions, logp_old, adv, i)
                flats[0].step()
                if returns:
                    critic_step.step(obs, returns[0], i)
                    flats[1].step()
                i += 1

    failure: list[BaseException] = []

    def critic_epochs(num_threads: int) -> None:
        try:
            torch.set_num_threads(num_threads)  # a new thread starts with torch's default
            with torch.inference_mode():  # thread-local
                _critic_epochs(critic_step, flats[1], batch, orders, minibatches)
        except BaseException as exc:
            failure.append(exc)

    with torch.inference_mode():
        if parallel:
            helper = threading.Thread(
                target=critic_epochs,
                args=(torch.get_num_threads(),),
                name="orch-critic-update",
                daemon=True,
            )
            helper.start()
            try:
                policy_epochs()
            finally:
                helper.join()
            if failure:
                raise failure[0]
        else:
            policy_epochs()
        totals = policy_step.totals(clip)
        if critic_step is not None:
            totals |= critic_step.totals()

    for flat in flats:
        flat.write_back(optimizer)
    return _in_metric_order(totals)


def _in_metric_order(totals: dict[str, float]) -> dict[str, float]:
    """The reference's order: policy_loss's metrics, then value_loss's, then entropy_bonus's."""
    order = ("policy_loss", "approx_kl", "clip_fraction", "value_loss", "entropy")
    return {key: totals[key] for key in order if key in totals}


# --- the critic's steps in an env process ------------------------------------------------------------
#
# Thread-level parallelism buys little here: a step is many small ops, and the two threads queue for
# the GIL. The VecEnv's env processes sit idle during the update and share memory with this one, so
# the critic's steps go there: its batch through the VecEnv's learner buffers, its parameters, Adam
# moments and the shuffles pickled (a few KiB, and the orders), the same ops as on a thread.


class Beside(Protocol):
    """Where work can run beside this process: `workers.sampling.VecEnv`."""

    def learner_buffers(self) -> tuple[np.ndarray, np.ndarray] | None: ...

    def start_beside(self, fn: Callable[..., Any], *args: Any) -> Any: ...


class CriticJob(NamedTuple):
    """What an env process needs to run a critic's fused steps (all numpy, picklable)."""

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


class CriticResult(NamedTuple):
    params: list[np.ndarray]
    state: list[tuple[float, np.ndarray, np.ndarray]]
    totals: dict[str, float]


def critic_job(
    critic: Critic,
    optimizer: torch.optim.Adam,
    orders: Sequence[torch.Tensor],
    minibatches: Sequence[slice],
    vf_coef: float,
) -> CriticJob:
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
            for st in states
        ],
        adam={"lr": group["lr"], "betas": tuple(group["betas"]), "eps": group["eps"]},
        rows=int(orders[0].numel()),
        orders=[o.numpy() for o in orders],
        minibatch_size=minibatches[0].stop - minibatches[0].start,
        minibatches=len(minibatches),
        vf_coef=vf_coef,
    )


def run_critic_job(arrays: dict[str, np.ndarray], job: CriticJob) -> CriticResult:
    """In an env process: the critic's steps of `fused_epochs` on the learner buffers."""
    torch.set_num_threads(1)
    critic = Critic(job.obs_dim, job.hidden)
    params = list(critic.parameters())
    optimizer = torch.optim.Adam(params, **job.adam)
    for k, (p, value) in enumerate(zip(params, job.params, strict=True)):
        if job.state is None:
            with torch.no_grad():
                p.copy_(torch.from_numpy(value))
        else:
            step, exp_avg, exp_avg_sq = job.state[k]
            store_adam(
                optimizer,
                p,
                torch.from_numpy(value),
                step,
                torch.from_numpy(exp_avg),
                torch.from_numpy(exp_avg_sq),
            )
    obs = torch.from_numpy(arrays["learner.obs"][: job.rows])
    returns = torch.from_numpy(arrays["learner.returns"][: job.rows])
    batch = _critic_batch(obs, returns)
    m = job.minibatch_size
    minibatches = [slice(k * m, (k + 1) * m) for k in range(job.minibatches)]
    orders = [torch.from_numpy(o) for o in job.orders]
    steps = len(orders) * len(minibatches)
    with torch.inference_mode():
        flat = FlatAdam(params, optimizer, steps, packed=[critic.value_net[0]])
        step = CriticStep(critic, flat, Workspace(), m, steps, job.vf_coef)
        _critic_epochs(step, flat, batch, orders, minibatches)
        totals = step.totals()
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


def _critic_batch(obs: torch.Tensor, returns: torch.Tensor) -> PPOBatch:
    from workers.algos.ppo import PPOBatch

    unused = torch.empty(0)  # the critic's steps read only observations and targets
    return PPOBatch(obs=obs, actions=unused, logp_old=unused, advantages=unused, returns=returns)


def _critic_epochs(
    step: CriticStep,
    flat: FlatAdam,
    batch: PPOBatch,
    orders: Sequence[torch.Tensor],
    minibatches: Sequence[slice],
) -> None:
    shuffled = ShuffledBatch(batch, batch.advantages, ["obs", "returns"], minibatches)
    i = 0
    for order in orders:
        shuffled.gather(order)
        for obs, returns in shuffled.views:
            step.step(obs, returns, i)
            flat.step()
            i += 1


def _epochs_with_critic_beside(
    policy: GaussianPolicy,
    critic: Critic,
    optimizer: torch.optim.Adam,
    batch: PPOBatch,
    advantages: torch.Tensor,
    orders: Sequence[torch.Tensor],
    minibatches: Sequence[slice],
    clip: float,
    entropy_coef: float,
    vf_coef: float,
    beside: Beside,
    buffers: tuple[np.ndarray, np.ndarray],
) -> dict[str, float]:
    n = batch.obs.shape[0]
    obs_buffer, returns_buffer = buffers
    np.copyto(obs_buffer[:n], batch.obs.numpy())
    np.copyto(returns_buffer[:n], batch.returns.numpy())
    pending = beside.start_beside(run_critic_job, critic_job(critic, optimizer, orders, minibatches, vf_coef))
    try:
        totals = fused_epochs(
            policy, None, optimizer, batch, advantages, orders, minibatches, clip, entropy_coef, 0.0
        )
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
    return _in_metric_order(totals | result.totals)
