"""Adam as `torch.optim.Adam(..., foreach=True)` computes it on CPU, without `torch.optim.Optimizer`.

torch.optim's base class wraps `add_param_group` (called by every constructor), `zero_grad`,
`state_dict` and `load_state_dict` so that their first call imports `torch._dynamo`, a compiler orch
does not use: 1.5-1.9 s of a fresh process on a 2-core machine, as long as importing torch itself,
paid by every training process (and every env process that runs a critic's update) before its first
iteration. This class keeps what orch reads of torch's Adam and nothing else:

- one parameter group, `param_groups[0]`, with torch's keys in torch's order (`lr` is set per
  iteration through it);
- `state[p]` holding torch's tensors (`step` a float32 scalar, `exp_avg`, `exp_avg_sq`), created as
  torch creates them on a parameter's first step;
- `state_dict()` / `load_state_dict()` in torch's layout, so snapshots are the same bytes and load
  into either optimizer;
- `step()`: torch's multi-tensor arithmetic, op for op (tests/test_adam.py holds every parameter and
  moment bit-equal to torch's Adam over many steps).

No weight decay, AMSGrad, maximize, capturable, fused or differentiable mode: orch's PPO and RARL
use none of them.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from copy import deepcopy
from typing import Any

import torch

UNSUPPORTED = (
    "weight_decay", "amsgrad", "maximize", "capturable", "differentiable", "fused", "decoupled_weight_decay",
)  # fmt: skip
"""torch Adam's options that this class does not compute (all off in its group)"""


class Adam:
    """torch's Adam over `params` (see the module); `lr`, `betas` and `eps` as torch takes them."""

    def __init__(
        self,
        params: Iterable[torch.Tensor],
        *,
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        params = list(params)
        if not params:
            raise ValueError("Adam got an empty parameter list")
        if len({id(p) for p in params}) != len(params):
            raise ValueError("Adam got a parameter more than once")
        if any(not p.is_leaf or p.is_complex() for p in params):
            raise ValueError("Adam takes real leaf tensors only")
        if not (lr >= 0 and eps >= 0 and all(0 <= b < 1 for b in betas)):
            raise ValueError(f"invalid Adam hyperparameters: lr {lr}, betas {betas}, eps {eps}")
        self.param_groups: list[dict[str, Any]] = [
            {
                "params": params,
                "lr": lr,
                "betas": betas,
                "eps": eps,
                "weight_decay": 0,
                "amsgrad": False,
                "maximize": False,
                "foreach": True,
                "capturable": False,
                "differentiable": False,
                "fused": None,
                "decoupled_weight_decay": False,
            }
        ]
        self.state: defaultdict[torch.Tensor, dict[str, torch.Tensor]] = defaultdict(dict)

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Every parameter's `grad` set to None (torch's default; `set_to_none=False` is refused)."""
        if not set_to_none:
            raise ValueError("this Adam clears gradients by setting them to None only")
        for p in self.param_groups[0]["params"]:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        """One step for the parameters that have a gradient, as torch's `_multi_tensor_adam` does it."""
        group = self.param_groups[0]
        params = [p for p in group["params"] if p.grad is not None]
        if not params:
            return
        if any(p.grad.is_sparse for p in params):
            raise RuntimeError("Adam does not take sparse gradients")
        grads = [p.grad for p in params]
        for p in params:
            state = self.state[p]
            if not state:
                state["step"] = torch.tensor(0.0, dtype=torch.float32)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        states = [self.state[p] for p in params]
        steps = [s["step"] for s in states]
        exp_avgs = [s["exp_avg"] for s in states]
        exp_avg_sqs = [s["exp_avg_sq"] for s in states]
        lr, eps = group["lr"], group["eps"]
        beta1, beta2 = group["betas"]

        torch._foreach_add_(steps, torch.tensor(1.0), alpha=1.0)
        torch._foreach_lerp_(exp_avgs, grads, 1 - beta1)
        torch._foreach_mul_(exp_avg_sqs, beta2)
        torch._foreach_addcmul_(exp_avg_sqs, grads, grads, 1 - beta2)
        bias_correction1 = [1 - beta1 ** s.item() for s in steps]
        bias_correction2 = [1 - beta2 ** s.item() for s in steps]
        step_size = [(lr / bc) * -1 for bc in bias_correction1]
        denom = torch._foreach_sqrt(exp_avg_sqs)
        torch._foreach_div_(denom, [bc**0.5 for bc in bias_correction2])
        torch._foreach_add_(denom, eps)
        torch._foreach_addcdiv_(params, exp_avgs, denom, step_size)

    def state_dict(self) -> dict[str, Any]:
        """torch's layout: `state` by parameter index (the same tensors, not copies) and
        `param_groups` with the hyperparameters and the indices under `params`, last."""
        group = self.param_groups[0]
        index = {id(p): i for i, p in enumerate(group["params"])}
        packed = {k: v for k, v in group.items() if k != "params"}
        packed["params"] = list(range(len(group["params"])))
        state = {index[id(p)]: values for p, values in self.state.items()}
        return {"state": state, "param_groups": [packed]}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """The state of `state_dict()` (this class's or torch's Adam's): its hyperparameters replace
        the group's, its moments are cast to each parameter's dtype and device (a tensor already of
        those is kept, as torch keeps it), `step` stays a float32 CPU scalar."""
        saved_groups = deepcopy(state_dict["param_groups"])
        if len(saved_groups) != 1:
            raise ValueError("loaded state dict has a different number of parameter groups")
        params = self.param_groups[0]["params"]
        saved = saved_groups[0]
        unsupported = [k for k in UNSUPPORTED if saved.get(k)]
        if unsupported:
            raise ValueError(f"loaded Adam state uses {', '.join(unsupported)}, which this Adam does not run")
        if len(saved["params"]) != len(params):
            raise ValueError(
                "loaded state dict contains a parameter group that doesn't match the size of "
                "optimizer's group"
            )
        by_index = dict(zip(saved["params"], params, strict=True))
        state: defaultdict[torch.Tensor, dict[str, torch.Tensor]] = defaultdict(dict)
        for i, values in state_dict["state"].items():
            if i not in by_index:
                continue
            p = by_index[i]
            loaded: dict[str, torch.Tensor] = {}
            for key, value in values.items():
                if key == "step":
                    is_tensor = isinstance(value, torch.Tensor)
                    loaded[key] = value if is_tensor else torch.tensor(float(value), dtype=torch.float32)
                else:
                    loaded[key] = value.to(dtype=p.dtype, device=p.device)
            state[p] = loaded
        saved["params"] = params
        for key in ("amsgrad", "maximize", "capturable", "differentiable", "decoupled_weight_decay"):
            saved.setdefault(key, False)
        saved.setdefault("foreach", None)
        saved.setdefault("fused", None)
        self.param_groups = [saved]
        self.state = state


AnyAdam = Adam | torch.optim.Adam
"""What the code that reads or writes Adam state takes: this class, or torch's own (tests compare the two)."""
