"""Policy and critic networks of Baselines ppo1's `MlpPolicy` (thesis §2.5, §3.5): tanh MLPs.

`GaussianPolicy` is the reference implementation of a `workers.algos.policy_spec.PolicySpec`; the
faster forms elsewhere are checked against it.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn
from torch.distributions import Normal

from workers.algos.policy_spec import PolicySpec, Supports, UnsupportedPolicyError
from workers.config import TANH_KERNELS

ACTIVATION_MODULES: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}


def normc_(weight: torch.Tensor, std: float, generator: torch.Generator | None = None) -> None:
    """ppo1's `normc_initializer`: Gaussian weights scaled so each output unit's incoming weights have
    L2 norm `std` (rows of a torch `[out, in]` weight, columns of TensorFlow's `[in, out]`)."""
    with torch.no_grad():
        w = torch.randn(weight.shape, generator=generator, dtype=weight.dtype)
        w *= std / w.square().sum(dim=1, keepdim=True).sqrt()
        weight.copy_(w)


def tanh_mlp(
    in_dim: int,
    hidden: Sequence[int],
    out_dim: int,
    out_std: float,
    generator: torch.Generator | None = None,
    activation: str = "tanh",
) -> nn.Sequential:
    """Linear-activation layers then a linear output; normc init (std 1 hidden, `out_std` output),
    zero biases. `activation`: a key of ACTIVATION_MODULES (ppo1's is tanh)."""
    layers: list[nn.Module] = []
    sizes = [in_dim, *hidden]
    for n_in, n_out in itertools.pairwise(sizes):
        layers += [nn.Linear(n_in, n_out), ACTIVATION_MODULES[activation]()]
    layers.append(nn.Linear(sizes[-1], out_dim))
    linears = [m for m in layers if isinstance(m, nn.Linear)]
    for i, linear in enumerate(linears):
        normc_(linear.weight, out_std if i == len(linears) - 1 else 1.0, generator)
        nn.init.zeros_(linear.bias)
    return nn.Sequential(*layers)


def in_place_tanh(buffer: torch.Tensor, kernel: str) -> Callable[[], object]:
    """A call that replaces `buffer` (contiguous, outside autograd) by its tanh, in its own memory, by
    `kernel` (the `tanh_kernel` key). torch's CPU tanh is the autograd reference's, within 1 ulp of
    the exact value, but takes ~3 ns an element here, ~40% of a Hopper update; numpy's SIMD kernel
    (the one the rollout's `NumpyActor` uses) takes ~0.2 ns, is also within 1 ulp, and differs from
    torch's in the last bit of about a third of the values."""
    if kernel not in TANH_KERNELS:
        raise ValueError(f"tanh_kernel must be one of {', '.join(TANH_KERNELS)}; got {kernel!r}")
    if kernel == "numpy":
        array = buffer.numpy()  # the same memory
        return lambda: np.tanh(array, out=array)
    return buffer.tanh_


def forward_with(mlp: nn.Sequential, x: torch.Tensor, tanh_kernel: str) -> torch.Tensor:
    """`mlp(x)`, its Tanh layers by `tanh_kernel`: torch's is `mlp(x)` itself; numpy's (outside
    autograd only) takes each Tanh in place on the Linear output before it."""
    if tanh_kernel == "torch":
        return mlp(x)
    for layer in mlp:
        if type(layer) is nn.Tanh:
            in_place_tanh(x, tanh_kernel)()  # x: a Linear's fresh, contiguous output
        else:
            x = layer(x)
    return x


def batch_invariant_forward(mlp: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """`mlp(x)` computed so each row's result is bit-identical whatever else is in the batch.

    A BLAS matmul may pick different kernels (and summation orders) for different batch sizes, so the
    same observation can give actions that differ in the last bits; over a long MuJoCo episode that
    changes the return. Evaluation uses this path so results do not depend on how seeds or snapshots
    are batched. Shapes: x [B, in] -> [B, out].
    """
    for layer in mlp:
        if isinstance(layer, nn.Linear):
            x = (x.unsqueeze(-2) * layer.weight).sum(-1) + layer.bias
        else:
            x = layer(x)
    return x


class GaussianPolicy(nn.Module):
    """Diagonal Gaussian policy: MLP mean (tanh, or `activation`), state-independent log-std vector
    (init 0). It takes observations already standardised (`PolicySpec`'s normaliser).

    Shapes: obs [B, obs_dim], actions [B, act_dim]; log-probs and entropies are summed over action
    dimensions, [B].
    """

    SUPPORTS = Supports("GaussianPolicy")

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (64, 64),
        generator: torch.Generator | None = None,
        activation: str = "tanh",
    ) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.hidden = tuple(hidden)
        self.mean_net = tanh_mlp(obs_dim, self.hidden, act_dim, 0.01, generator, activation)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    @classmethod
    def from_spec(cls, spec: PolicySpec, generator: torch.Generator | None = None) -> GaussianPolicy:
        cls.SUPPORTS.check(spec)
        return cls(spec.obs_dim, spec.act_dim, spec.hidden, generator, spec.activation)

    @property
    def spec(self) -> PolicySpec:
        """What this policy is, read from its layers (so an edited `mean_net` is described as it is);
        `UnsupportedPolicyError` where no `PolicySpec` describes them."""
        layers = list(self.mean_net)
        linears, activations = layers[0::2], layers[1::2]
        kinds = {type(m) for m in activations}
        names = [name for name, module in ACTIVATION_MODULES.items() if {module} == kinds]
        widths = [m.out_features for m in linears[:-1] if isinstance(m, nn.Linear)]
        if (
            type(self.mean_net) is not nn.Sequential
            or any(type(m) is not nn.Linear or m.bias is None for m in linears)
            or (activations and not names)
            or len(widths) != len(activations)
        ):
            raise UnsupportedPolicyError(f"no PolicySpec describes this mean network: {self.mean_net}")
        return PolicySpec(self.obs_dim, self.act_dim, tuple(widths), names[0] if names else "tanh")

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The mean action, [B, act_dim]."""
        return self.mean_net(obs)

    def distribution(self, obs: torch.Tensor, tanh_kernel: str = "torch") -> Normal:
        """`tanh_kernel` other than torch's only outside autograd (`forward_with`)."""
        return Normal(forward_with(self.mean_net, obs, tanh_kernel), self.log_std.exp(), validate_args=False)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor, tanh_kernel: str = "torch") -> torch.Tensor:
        """Summed over action dimensions."""
        return self.distribution(obs, tanh_kernel).log_prob(actions).sum(-1)

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        return self.distribution(obs).entropy().sum(-1)

    def evaluate_actions(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(log-prob [B], entropy [B]) from one forward pass."""
        dist = self.distribution(obs)
        return dist.log_prob(actions).sum(-1), dist.entropy().sum(-1)

    def sample(self, obs: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Actions mean + std * noise; `noise` [B, act_dim] standard normal (drawn here if None)."""
        mean = self.mean_net(obs)
        if noise is None:
            noise = torch.randn_like(mean)
        return mean + self.log_std.exp() * noise

    def mean_action(self, obs: torch.Tensor, *, batch_invariant: bool = False) -> torch.Tensor:
        """The deterministic action used at evaluation, [B, act_dim]."""
        if batch_invariant:
            return batch_invariant_forward(self.mean_net, obs)
        return self.mean_net(obs)


class Critic(nn.Module):
    """State-value network V(s): tanh MLP with normc init (std 1 everywhere, as ppo1's `vpred`)."""

    def __init__(
        self, obs_dim: int, hidden: Sequence[int] = (64, 64), generator: torch.Generator | None = None
    ) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.hidden = tuple(hidden)
        self.value_net = tanh_mlp(obs_dim, self.hidden, 1, out_std=1.0, generator=generator)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """V(obs), [B] for obs [B, obs_dim] (leading dims are kept: [..., obs_dim] -> [...])."""
        return self.value_net(obs).squeeze(-1)

    def values(self, obs: torch.Tensor, tanh_kernel: str) -> torch.Tensor:
        """`self(obs)` outside autograd, its tanh by `tanh_kernel`."""
        if tanh_kernel == "torch":
            return self(obs)
        return forward_with(self.value_net, obs, tanh_kernel).squeeze(-1)
