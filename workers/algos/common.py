"""What PPO and the RARL family share: Adam as ppo1 sets it, the lr and clip schedules, the
normaliser's update before each batch, the envs' fresh start after a resume, and the parts every
training snapshot has."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

from db.store import Role
from workers.algos.adam import Adam, AnyAdam
from workers.algos.normalizer import RunningMeanStd
from workers.sampling import VecEnv
from workers.snapshot import Metadata, SnapshotFormatError, Tensors

if TYPE_CHECKING:
    from workers.config import TrainConfig

ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-5


def make_adam(params: Iterable[torch.nn.Parameter], lr: float) -> Adam:
    """ppo1's Adam over `params`: torch's foreach arithmetic (`workers.algos.adam`)."""
    return Adam(list(params), lr=lr, betas=ADAM_BETAS, eps=ADAM_EPS)


def schedule_multiplier(schedule: str, iteration: int, total_iterations: int) -> float:
    """ppo1's multiplier for iteration 1..total: 1 (constant) or 1 - (iteration - 1) / total (linear).

    ppo1 computes it before the iteration from the steps done so far, so the first iteration runs at
    the full value and the last at 1/total.
    """
    if schedule == "constant":
        return 1.0
    if schedule == "linear":
        return max(1.0 - (iteration - 1) / total_iterations, 0.0)
    raise ValueError(f"unknown schedule {schedule!r}: expected 'constant' or 'linear'")


class Schedule(NamedTuple):
    """An iteration's step size and clipping parameter."""

    lr: float
    clip: float


def iteration_schedule(
    lr: float, lr_schedule: str, clip: float, clip_schedule: str, iteration: int, total_iterations: int
) -> Schedule:
    return Schedule(
        lr * schedule_multiplier(lr_schedule, iteration, total_iterations),
        clip * schedule_multiplier(clip_schedule, iteration, total_iterations),
    )


def training_env_kwargs(config: TrainConfig) -> dict[str, Any]:
    """`workers.envs.make`'s keyword arguments for a run's training envs: its time limit, and the RARL
    family's adversary (where it pushes, how hard). Keys at their defaults are left out."""
    kwargs: dict[str, Any] = {}
    if config.max_episode_steps is not None:
        kwargs["max_episode_steps"] = config.max_episode_steps
    if config.is_rarl:
        kwargs |= {"adversary": True, "adversary_max_force": config.adversary_max_force}
        if config.adversary_body is not None:
            kwargs["adversary_body"] = config.adversary_body
    return kwargs


def update_before_batch(obs_rms: RunningMeanStd, obs: np.ndarray, update_normalizer: str) -> RunningMeanStd:
    """Update `obs_rms` with a rollout's observations [B, obs_dim] and return the statistics its batch
    is normalised with: `obs_rms` itself, updated (`updated`, ppo1), or a copy of it as the rollout was
    collected with it (`collected`)."""
    collected_with = obs_rms.copy() if update_normalizer == "collected" else obs_rms
    obs_rms.update(obs)
    return collected_with


def set_lr(optimizers: Iterable[AnyAdam], lr: float) -> None:
    for optimizer in optimizers:
        for group in optimizer.param_groups:
            group["lr"] = lr


def explained_variance(predicted: torch.Tensor, target: torch.Tensor) -> float:
    """1 - Var[target - predicted] / Var[target]; NaN when the targets are constant."""
    target_var = target.var(correction=0)
    if target_var == 0:
        return math.nan
    return float(1.0 - (target - predicted).var(correction=0) / target_var)


class EnvStarts:
    """Fresh episodes before the first rollout and after every resume: env i reset with seed
    `seed + iteration * N + i` (a mid-episode MuJoCo state is not in a snapshot, and a resumed run
    must not replay its first episodes)."""

    def __init__(self, vec_env: VecEnv, seed: int) -> None:
        self.vec_env, self.seed = vec_env, seed
        self.pending = True

    def ensure(self, iteration: int) -> None:
        """Reset the envs if a fresh start is pending, for a run `iteration` iterations in."""
        if self.pending:
            self.vec_env.reset(seed=self.seed + iteration * self.vec_env.num_envs)
            self.pending = False


def progress_metadata(algorithm: str, role: Role, iteration: int, timesteps: int) -> Metadata:
    """The metadata every snapshot of a training run starts its own keys with."""
    return {
        "algorithm": algorithm,
        "role": role.value,
        "iteration": str(iteration),
        "timesteps": str(timesteps),
    }


def progress_of(metadata: Metadata) -> tuple[int, int]:
    """(iteration, timesteps) of a snapshot, for resuming."""
    try:
        return int(metadata["iteration"]), int(metadata["timesteps"])
    except KeyError as exc:
        raise SnapshotFormatError(f"snapshot has no {exc.args[0]}; it cannot be resumed") from exc


def assemble(parts: Sequence[tuple[Tensors, Metadata]]) -> tuple[Tensors, Metadata]:
    """Snapshot parts merged in order (later keys after earlier ones)."""
    tensors: Tensors = {}
    metadata: Metadata = {}
    for part_tensors, part_metadata in parts:
        tensors |= part_tensors
        metadata |= part_metadata
    return tensors, metadata
