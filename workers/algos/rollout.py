"""What PPO's and RARL's collect loops share: policies handed to the envs' collect, normalised inputs,
the critic's values of a rollout."""

from __future__ import annotations

import concurrent.futures

import numpy as np
import torch

from workers.actors import ActorParams, NumpyActor
from workers.algos.networks import Critic, GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.fastenv import default_threads

NORMALIZE_BLOCK_ROWS = 512
"""Rows standardised per block: a block's float64 intermediate stays in cache (a whole Humanoid
rollout's would be 91 MB, written and read four times)."""


def normalized_tensor(obs_rms: RunningMeanStd, obs: np.ndarray) -> torch.Tensor:
    """`obs` [..., obs_dim] standardised and clipped by `obs_rms`, as float32 for the networks.

    Computed block by block of rows; every op is elementwise, so the result is the same as one pass."""
    flat = obs.reshape(-1, obs.shape[-1])
    out = np.empty(flat.shape, dtype=np.float32)
    block = np.empty((min(NORMALIZE_BLOCK_ROWS, flat.shape[0]), flat.shape[1]), dtype=np.float64)
    for start in range(0, flat.shape[0], NORMALIZE_BLOCK_ROWS):
        rows = flat[start : start + NORMALIZE_BLOCK_ROWS]
        out[start : start + rows.shape[0]] = obs_rms.normalize(rows, out=block[: rows.shape[0]])
    return torch.from_numpy(out.reshape(obs.shape))


def rollout_values(
    critic: Critic,
    obs_rms: RunningMeanStd,
    obs: torch.Tensor,
    next_obs: torch.Tensor,
    tanh_kernel: str = "torch",
) -> tuple[torch.Tensor, torch.Tensor]:
    """V(obs) and V(next_obs) under `obs_rms`: [T, N] each for observations [T, N, obs_dim], the
    critic's tanh by `tanh_kernel`.

    With a second CPU (`default_threads`) V(next_obs) is computed on a helper thread while this one
    computes V(obs): numpy's and torch's kernels release the GIL, and each result is the same
    computation as alone. At the end of a rollout the env processes are idle, so the second core is.
    """

    def values(x: torch.Tensor, num_threads: int) -> torch.Tensor:
        torch.set_num_threads(num_threads)  # a new thread starts with torch's default
        with torch.no_grad():
            return critic.values(normalized_tensor(obs_rms, x.numpy()), tanh_kernel)

    threads = torch.get_num_threads()
    if default_threads(2) < 2:
        return values(obs, threads), values(next_obs, threads)
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="orch-critic-values") as helper:
        later = helper.submit(values, next_obs, threads)
        return values(obs, threads), later.result()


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
