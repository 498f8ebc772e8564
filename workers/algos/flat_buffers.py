"""The hand-written update's memory layout: parameters, gradients and Adam moments in flat buffers,
activation buffers shared between networks, and per-epoch shuffled copies of a batch.

`FlatAdam` is torch's Adam over one flat float32 buffer: at the end of an update the values and the
moments are copied back into the very same parameter tensors and `optimizer.state[p]` tensors
(`step`, `exp_avg`, `exp_avg_sq`, created as torch's Adam creates them on a first step), so snapshots
and resume see exactly what torch's Adam leaves and any update may take either backend.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import torch
from torch import nn

from workers.algos.adam import AnyAdam
from workers.algos.batch import PPOBatch

ALIGN = 16
"""Each parameter's slice of a flat buffer starts at a multiple of this many floats (64 bytes)."""


def scalar(value: float) -> torch.Tensor:
    """A 0-dim float32 tensor: as an operand it gives the same result as the Python float (which torch
    casts to float32 anyway), without the per-op cast."""
    return torch.tensor(value, dtype=torch.float32)


def first_linear(net: nn.Sequential) -> nn.Linear:
    """`net`'s first layer: a Linear in the networks the manual update supports (it checks them)."""
    return cast(nn.Linear, net[0])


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
        optimizer: AnyAdam,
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
        self._beta2, self._eps = scalar(self.beta2), scalar(self.eps)
        # torch's sqrt(1 - beta2^t) for the coming steps t, each as the float32 it becomes in the op
        self._bias_correction2_sqrt = torch.tensor(
            [(1 - self.beta2 ** (self.steps + k)) ** 0.5 for k in range(1, steps + 1)], dtype=torch.float32
        ).unbind(0)
        self._taken = 0

    def view(self, buffer: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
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

    def write_back(self, optimizer: AnyAdam) -> None:
        for p in self.params:
            store_adam(
                optimizer, p, self.view(self.value, p), self.steps,
                self.view(self.exp_avg, p), self.view(self.exp_avg_sq, p),
            )  # fmt: skip


def store_adam(
    optimizer: AnyAdam,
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
            buffer = self._buffers[key] = torch.empty(cast(tuple[int, ...], key[-1]))
        return buffer


class ShuffledBatch:
    """Per-epoch shuffled copies of some of a batch's tensors, and their minibatch views.

    `fields` among: obs (copied into [B, obs_dim + 1], a ones column appended), actions (transposed,
    [act_dim, B]), logp_old (+ `logp_offset`: `PolicyStep` takes it with act_dim * log sqrt(2 pi)
    added), advantages, returns.
    `gather(order)` fills the copies in that order; `views[k]` are minibatch k's views, one per field.
    """

    def __init__(
        self,
        batch: PPOBatch,
        advantages: torch.Tensor,
        fields: Sequence[str],
        minibatches: Sequence[slice],
        logp_offset: float = 0.0,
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
        self._logp_offset = scalar(logp_offset)
        self.views = [
            tuple(copies[f][:, mb] if f == "actions" else copies[f][mb] for f in fields) for mb in minibatches
        ]

    def gather(self, order: torch.Tensor) -> None:
        for source, dim, target in self._gathers:
            torch.index_select(source, dim, order, out=target)
        if self._logp_old is not None:
            self._logp_old.add_(self._logp_offset)
