"""What PPO's and RARL's collect loops share: policies handed to the envs' collect, normalised inputs."""

from __future__ import annotations

import numpy as np
import torch

from workers.actors import ActorParams, NumpyActor
from workers.algos.networks import GaussianPolicy
from workers.algos.normalizer import RunningMeanStd


def normalized_tensor(obs_rms: RunningMeanStd, obs: np.ndarray) -> torch.Tensor:
    """`obs` standardised and clipped by `obs_rms`, as float32 for the networks."""
    return torch.from_numpy(obs_rms.normalize(obs).astype(np.float32))


def actor_params(policy: GaussianPolicy, obs_rms: RunningMeanStd, first_column: int = 0) -> ActorParams:
    """`policy` and `obs_rms` as the arrays `VecEnv.collect` samples actions with (a copy: later
    changes to the policy do not reach it); `UnsupportedPolicyError` for a policy `NumpyActor` does not
    compute."""
    spec = policy.spec
    NumpyActor.SUPPORTS.check(spec)
    linears = [m for m in policy.mean_net if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        return ActorParams(
            weights=tuple(
                np.ascontiguousarray(m.weight.detach().numpy().T, dtype=np.float32) for m in linears
            ),
            biases=tuple(m.bias.detach().numpy().astype(np.float32, copy=True) for m in linears),
            std=policy.log_std.detach().exp().numpy().astype(np.float32, copy=True),
            obs_mean=obs_rms.mean.astype(np.float64, copy=True),
            obs_scale=obs_rms.scale,
            obs_clip=spec.obs_clip,
            first_column=first_column,
            activation=spec.activation,
        )
