"""The evaluation job: run stored policies on a target env and summarise their episode returns.

For a snapshot, seed i in range(episodes) is one stream of episodes: the env is reset with seed i,
then without a seed after each episode, for `steps_per_seed` steps in all (thesis §5.1: 2048 steps
from each of 32 seeded envs). The `episodes` streams of a snapshot are stepped together and their
actions computed in one batched forward pass, which is batch-invariant (see
`networks.batch_invariant_forward`), so a result never depends on how seeds are batched.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from db.store import SnapshotStore
from workers.algos.networks import GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.sampling import VecEnv
from workers.snapshot import load_policy

STOCHASTIC_SEED = 0
"""Seed of the action noise when `deterministic=False` (the same for every snapshot)."""


@dataclass(frozen=True)
class SnapshotToEvaluate:
    snapshot_id: int
    uri: str


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    episode: int
    """index of the episode within its seed's stream"""
    return_: float
    length: int
    complete: bool
    """False only for a stream that ended no episode within its budget; its cut episode is kept"""


@dataclass(frozen=True)
class SnapshotEvaluation:
    snapshot_id: int
    target: str
    episodes: tuple[EpisodeResult, ...]
    mean_return: float
    std_return: float
    mean_length: float


def evaluate(
    store_url: str,
    snapshots: Sequence[SnapshotToEvaluate],
    target: str,
    episodes: int,
    steps_per_seed: int,
    deterministic: bool = True,
) -> list[SnapshotEvaluation]:
    """Evaluate each snapshot on `target` with `episodes` seeded streams of `steps_per_seed` steps.

    The episode cut by the budget is dropped, unless its stream finished none: then it is kept with
    `complete=False`, so every seed has at least one row. Mean and (population) std are over the rows.
    """
    if episodes < 1 or steps_per_seed < 1:
        raise ValueError(f"episodes and steps_per_seed must be at least 1; got {episodes}, {steps_per_seed}")
    torch.set_num_threads(1)
    store = SnapshotStore(store_url)
    with VecEnv(target, num_envs=episodes, seed=0) as vec_env:
        results = []
        for snapshot in snapshots:
            policy, obs_rms = load_policy(store, snapshot.uri)
            rows = run_episodes(vec_env, policy, obs_rms, steps_per_seed, deterministic)
            results.append(summarise(snapshot.snapshot_id, target, rows))
        return results


def run_episodes(
    vec_env: VecEnv,
    policy: GaussianPolicy,
    obs_rms: RunningMeanStd,
    steps_per_seed: int,
    deterministic: bool = True,
) -> tuple[EpisodeResult, ...]:
    """Reset env i of `vec_env` with seed i and play `steps_per_seed` steps; the episode rows by seed."""
    if policy.obs_dim != vec_env.obs_dim or policy.act_dim != vec_env.act_dim:
        raise ValueError(
            f"policy is for obs_dim={policy.obs_dim}, act_dim={policy.act_dim}; env {vec_env.env_name} "
            f"has obs_dim={vec_env.obs_dim}, act_dim={vec_env.act_dim}"
        )
    n = vec_env.num_envs
    finished: list[list[EpisodeResult]] = [[] for _ in range(n)]
    generator = None if deterministic else torch.Generator().manual_seed(STOCHASTIC_SEED)
    std = policy.log_std.detach().exp()
    obs = vec_env.reset(seed=0)
    with torch.no_grad():
        for _ in range(steps_per_seed):
            normalized = torch.from_numpy(obs_rms.normalize(obs).astype(np.float32))
            actions = policy.mean_action(normalized, batch_invariant=True)
            if generator is not None:
                actions = actions + std * torch.randn(actions.shape, generator=generator)
            step = vec_env.step(actions.numpy())
            for i in np.flatnonzero(step.terminated | step.truncated):
                finished[i].append(
                    EpisodeResult(
                        seed=int(i),
                        episode=len(finished[i]),
                        return_=float(step.episode_returns[i]),
                        length=int(step.episode_lengths[i]),
                        complete=True,
                    )
                )
            obs = step.obs
    rows: list[EpisodeResult] = []
    for i, stream in enumerate(finished):
        if not stream:
            return_, length = vec_env.running_episode(i)
            stream = [EpisodeResult(seed=i, episode=0, return_=return_, length=length, complete=False)]
        rows.extend(stream)
    return tuple(rows)


def summarise(snapshot_id: int, target: str, rows: Sequence[EpisodeResult]) -> SnapshotEvaluation:
    returns = np.array([row.return_ for row in rows], dtype=np.float64)
    lengths = np.array([row.length for row in rows], dtype=np.float64)
    return SnapshotEvaluation(
        snapshot_id=snapshot_id,
        target=target,
        episodes=tuple(rows),
        mean_return=float(returns.mean()),
        std_return=float(returns.std()),
        mean_length=float(lengths.mean()),
    )
