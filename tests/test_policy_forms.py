"""Every implementation of a policy against the torch reference, for every `PolicySpec` it may get.

An implementation either computes the reference's actions (to float32 rounding) or refuses the policy
with `UnsupportedPolicyError`, as its `SUPPORTS` declares; none runs a policy as something else (a
ReLU policy collected with tanh).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import torch

from workers.actors import NumpyActor
from workers.algos import manual_update
from workers.algos.networks import GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.algos.policy_spec import PolicySpec, Supports, UnsupportedPolicyError
from workers.algos.rollout import actor_params
from workers.evaluate import StackedPolicies
from workers.snapshot import policy_from_state, policy_state

ROWS = 8


def mean_by_torch(policy: GaussianPolicy, rms: RunningMeanStd, obs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return policy(torch.from_numpy(rms.normalize(obs).astype(np.float32))).numpy()


def mean_batch_invariant(policy: GaussianPolicy, rms: RunningMeanStd, obs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        x = torch.from_numpy(rms.normalize(obs).astype(np.float32))
        return policy.mean_action(x, batch_invariant=True).numpy()


def mean_numpy_actor(policy: GaussianPolicy, rms: RunningMeanStd, obs: np.ndarray) -> np.ndarray:
    out = np.empty((len(obs), policy.act_dim), dtype=np.float32)
    NumpyActor(actor_params(policy, rms), len(obs)).mean(obs, out)
    return out


def mean_stacked(policy: GaussianPolicy, rms: RunningMeanStd, obs: np.ndarray) -> np.ndarray:
    stacked = StackedPolicies.stack([(policy, rms)])
    with torch.no_grad():
        return stacked.mean_actions(stacked.normalize(obs[None]))[0].numpy()


def mean_manual_update(policy: GaussianPolicy, rms: RunningMeanStd, obs: np.ndarray) -> np.ndarray:
    return manual_update.mean_actions(policy, torch.from_numpy(rms.normalize(obs).astype(np.float32))).numpy()


def mean_after_snapshot(policy: GaussianPolicy, rms: RunningMeanStd, obs: np.ndarray) -> np.ndarray:
    loaded, loaded_rms = policy_from_state(*policy_state(policy, rms))
    assert loaded.spec == policy.spec
    return mean_by_torch(loaded, loaded_rms, obs)


FORMS: dict[str, tuple[Callable[..., np.ndarray], Supports]] = {
    "batch_invariant_forward": (mean_batch_invariant, GaussianPolicy.SUPPORTS),
    "NumpyActor": (mean_numpy_actor, NumpyActor.SUPPORTS),
    "StackedPolicies": (mean_stacked, StackedPolicies.SUPPORTS),
    "manual update": (mean_manual_update, manual_update.SUPPORTS),
    "snapshot": (mean_after_snapshot, GaussianPolicy.SUPPORTS),
}
SPECS = [
    PolicySpec(11, 3),
    PolicySpec(11, 3, activation="relu"),
    PolicySpec(17, 6, (32, 48, 16)),
    PolicySpec(5, 1, (8,), activation="relu"),
    PolicySpec(4, 2, ()),
]


def lively(spec: PolicySpec, seed: int = 0) -> tuple[GaussianPolicy, RunningMeanStd, np.ndarray]:
    """A policy with large actions and log stds off 0, a non-trivial normaliser, observations some of
    which standardise beyond the clip."""
    g = torch.Generator().manual_seed(seed)
    policy = GaussianPolicy.from_spec(spec, generator=g)
    with torch.no_grad():
        policy.mean_net[-1].weight.mul_(100.0)
        policy.log_std.copy_(0.3 * torch.randn(spec.act_dim, generator=g))
    rng = np.random.default_rng(seed)
    rms = RunningMeanStd(spec.obs_dim)
    rms.update(rng.normal(scale=0.5, size=(64, spec.obs_dim)))
    return policy, rms, rng.normal(scale=3.0, size=(ROWS, spec.obs_dim))


@pytest.mark.parametrize("spec", SPECS, ids=str)
@pytest.mark.parametrize("form", list(FORMS))
def test_every_form_computes_the_reference_or_refuses(form: str, spec: PolicySpec) -> None:
    mean_of, supports = FORMS[form]
    policy, rms, obs = lively(spec)
    assert policy.spec == spec
    if not supports.covers(spec):
        with pytest.raises(UnsupportedPolicyError):
            mean_of(policy, rms, obs)
        return
    expected = mean_by_torch(policy, rms, obs)
    assert np.abs(rms.normalize(obs)).max() == 5.0  # the clip is exercised
    np.testing.assert_allclose(mean_of(policy, rms, obs), expected, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("spec", SPECS[:2], ids=str)
def test_the_std_and_the_normaliser_are_the_references(spec: PolicySpec) -> None:
    policy, rms, obs = lively(spec)
    noise = torch.randn(ROWS, spec.act_dim, generator=torch.Generator().manual_seed(1))
    out = np.empty((ROWS, spec.act_dim), dtype=np.float32)
    NumpyActor(actor_params(policy, rms), ROWS).sample(obs, noise.numpy(), out)
    with torch.no_grad():
        expected = policy.sample(torch.from_numpy(rms.normalize(obs).astype(np.float32)), noise).numpy()
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-4)
    stacked = StackedPolicies.stack([(policy, rms)])
    assert torch.equal(stacked.action_std[0, 0], policy.log_std.detach().exp())
    assert torch.equal(
        stacked.normalize(obs[None])[0], torch.from_numpy(rms.normalize(obs).astype(np.float32))
    )


def test_a_policy_no_spec_describes_is_refused_everywhere() -> None:
    policy, rms, _ = lively(PolicySpec(11, 3))
    policy.mean_net[1] = torch.nn.ReLU()  # tanh after the second layer, ReLU after the first
    with pytest.raises(UnsupportedPolicyError):
        actor_params(policy, rms)
    with pytest.raises(UnsupportedPolicyError):
        StackedPolicies.stack([(policy, rms)])
    assert not manual_update.supports(
        policy, None, torch.optim.Adam(policy.parameters()), manual_batch(11, 3)
    )


def test_policies_of_different_specs_do_not_stack() -> None:
    tanh, rms, _ = lively(PolicySpec(11, 3))
    relu, _, _ = lively(PolicySpec(11, 3, activation="relu"))
    with pytest.raises(UnsupportedPolicyError, match="one PolicySpec"):
        StackedPolicies.stack([(tanh, rms), (relu, rms)])


def test_the_spec_refuses_what_no_implementation_has() -> None:
    with pytest.raises(ValueError, match="activation"):
        PolicySpec(11, 3, activation="gelu")
    with pytest.raises(ValueError, match="std"):
        PolicySpec(11, 3, std="state_dependent")


def manual_batch(obs_dim: int, act_dim: int):
    from workers.algos.batch import PPOBatch

    n = 4
    return PPOBatch(torch.zeros(n, obs_dim), torch.zeros(n, act_dim), *(torch.zeros(n) for _ in range(3)))
