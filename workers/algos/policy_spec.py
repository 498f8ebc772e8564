"""One description of a policy, from which every implementation of it is built.

A policy is a diagonal Gaussian: mean = MLP(standardise(obs)), std = exp(log_std) with log_std a
learned vector independent of the state. `PolicySpec` says everything that fixes its forward pass;
the implementations (each a faster form of the same numbers) are built from it and each declares
what it `Supports`, checked when it is built, so a policy is never run by a form that would compute
something else:

    implementation                              where                           activations
    GaussianPolicy (torch, the reference)       workers.algos.networks          tanh, relu
    batch_invariant_forward                     workers.algos.networks          tanh, relu
    NumpyActor (the collect loop)               workers.actors                  tanh, relu
    StackedPolicies (evaluation)                workers.evaluate                tanh, relu
    TanhMLP / PolicyStep (the manual update)    workers.algos.manual_update     tanh (else autograd)

tests/test_policy_forms.py holds every one against the torch reference. Normalisation is
`workers.algos.normalizer.standardize` (the collect loop inlines its three ops).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from workers.algos.normalizer import OBS_CLIP, VAR_EPSILON

ACTIVATIONS = ("tanh", "relu")
"""hidden-layer activations a policy may have"""
STD_PARAMETRISATIONS = ("log_std",)
"""log_std: a learned state-independent vector, std = exp(log_std) (init 0)"""


class UnsupportedPolicyError(ValueError):
    """An implementation was asked to run a policy it does not compute exactly."""


@dataclass(frozen=True)
class PolicySpec:
    """What fixes a policy's actions, given its weights."""

    obs_dim: int
    act_dim: int
    hidden: tuple[int, ...] = (64, 64)
    """widths of the hidden layers"""
    activation: str = "tanh"
    """after every hidden layer: one of ACTIVATIONS"""
    std: str = "log_std"
    """how the action std is parametrised: one of STD_PARAMETRISATIONS"""
    obs_clip: float = OBS_CLIP
    """standardised observations are clipped to ±obs_clip"""
    var_eps: float = VAR_EPSILON
    """added to the normaliser's variance before its square root"""

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}; got {self.activation!r}")
        if self.std not in STD_PARAMETRISATIONS:
            raise ValueError(f"std must be one of {', '.join(STD_PARAMETRISATIONS)}; got {self.std!r}")
        if self.obs_dim < 1 or self.act_dim < 1 or any(h < 1 for h in self.hidden):
            raise ValueError(f"dimensions must be positive: {self.obs_dim}, {self.act_dim}, {self.hidden}")


@dataclass(frozen=True)
class Supports:
    """What one implementation computes exactly."""

    name: str
    activations: Sequence[str] = ACTIVATIONS
    std: Sequence[str] = STD_PARAMETRISATIONS
    min_hidden_layers: int = 0

    def covers(self, spec: PolicySpec) -> bool:
        return (
            spec.activation in self.activations
            and spec.std in self.std
            and len(spec.hidden) >= self.min_hidden_layers
            and spec.obs_clip == OBS_CLIP
            and spec.var_eps == VAR_EPSILON
        )

    def check(self, spec: PolicySpec) -> None:
        """Raise `UnsupportedPolicyError` unless this implementation computes `spec` exactly."""
        if not self.covers(spec):
            raise UnsupportedPolicyError(
                f"{self.name} runs policies with activation in {tuple(self.activations)}, std in "
                f"{tuple(self.std)}, at least {self.min_hidden_layers} hidden layers and the normaliser's "
                f"clip {OBS_CLIP} and eps {VAR_EPSILON}; this one is {spec}"
            )
