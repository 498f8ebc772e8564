"""The evaluation job: run stored policies on a target env and summarise their episode returns.

For a snapshot, seed i in range(episodes) is one stream of episodes: the env is reset with seed i,
then without a seed after each episode, for `steps_per_seed` steps in all (thesis §5.1: 2048 steps
from each of 32 seeded envs).

A job steps the (snapshot, seed) streams of all its snapshots together: one observation batch
[S, E, obs_dim], one forward pass with the snapshots' weights stacked on a leading axis, one env step
for every stream. The forward pass is batch-invariant (see `networks.batch_invariant_forward`) and every
other operation is elementwise, so a stream's returns are bit-identical to evaluating its snapshot and
seed alone, whatever else shares the batch.

Stepping: Hopper and Humanoid targets run on `workers.fastenv` (one compiled model, a MjData per
stream, Gymnasium's observation and reward computed for all streams at once, bit-identical); any
other env steps one Gymnasium env per stream. A job is one process and one thread: the scheduler runs
one job per CPU (BENCHMARKS.md, Evaluation).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar, Protocol, cast

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from db.store import SnapshotStore, StoreError, sha256_of_uri
from workers.algos.networks import GaussianPolicy
from workers.algos.normalizer import RunningMeanStd, standardize
from workers.algos.policy_spec import Supports, UnsupportedPolicyError
from workers.envs import make as make_env
from workers.fastenv import FastSpec, SliceBuffers, fast_spec, make_batch
from workers.jobs import EpisodeResult, SnapshotEvaluation, SnapshotToEvaluate
from workers.node import node_identity
from workers.snapshot import load_policy

STOCHASTIC_SEED = 0
"""Seed of the action noise when `deterministic=False` (the same for every snapshot)."""
MAX_STREAMS = 2048
"""Most (snapshot, seed) streams stepped at once; a bigger job runs in several passes."""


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
    Results come in the order of `snapshots`, one per snapshot: a snapshot that cannot be loaded
    (corrupt, missing, not a policy) gets a result with its `error`, and the others are evaluated.
    """
    if episodes < 1 or steps_per_seed < 1:
        raise ValueError(f"episodes and steps_per_seed must be at least 1; got {episodes}, {steps_per_seed}")
    store = SnapshotStore(store_url)
    results: list[SnapshotEvaluation | None] = [None] * len(snapshots)
    loaded: dict[int, tuple[GaussianPolicy, RunningMeanStd]] = {}
    for i, snapshot in enumerate(snapshots):
        try:
            loaded[i] = load_policy(store, snapshot.uri)
        except Exception as exc:  # corrupt, missing, malformed: this snapshot's result says so
            results[i] = unevaluated(snapshot, target, exc)
    healthy = list(loaded)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one job per CPU; also keeps elementwise kernels unsplit (batch-invariant)
    try:
        groups = architecture_groups([loaded[i][0] for i in healthy])
        for positions in passes(groups, episodes):
            indices = [healthy[p] for p in positions]
            stacked = StackedPolicies.stack([loaded[i] for i in indices])
            streams = make_streams(target, len(indices) * episodes)
            try:
                rows = run_streams(streams, stacked, episodes, steps_per_seed, deterministic)
            finally:
                streams.close()
            for i, snapshot_rows in zip(indices, rows, strict=True):
                results[i] = summarise(snapshots[i].snapshot_id, target, snapshot_rows)
    finally:
        torch.set_num_threads(threads)  # a caller that also trains keeps its threads
    node = node_identity()
    return [dataclasses.replace(r, node=node) for r in results if r is not None]


def unevaluated(snapshot: SnapshotToEvaluate, target: str, exc: Exception) -> SnapshotEvaluation:
    """The result of a snapshot that could not be loaded: its id, sha256 and why, no episodes."""
    try:
        sha = sha256_of_uri(snapshot.uri)
    except StoreError:
        sha = "unknown"
    text = str(exc).strip()
    reason = f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}"
    return SnapshotEvaluation(
        snapshot_id=snapshot.snapshot_id,
        target=target,
        episodes=(),
        mean_return=math.nan,
        std_return=math.nan,
        mean_length=math.nan,
        error=f"snapshot {snapshot.snapshot_id} (sha256 {sha}) could not be loaded: {reason}"[:1000],
    )


def passes(groups: Sequence[list[int]], episodes: int) -> list[list[int]]:
    """The groups cut so that no pass steps more than MAX_STREAMS streams (memory; results unchanged)."""
    size = max(1, MAX_STREAMS // episodes)
    return [group[k : k + size] for group in groups for k in range(0, len(group), size)]


def architecture_groups(policies: Sequence[GaussianPolicy]) -> list[list[int]]:
    """Indices of `policies` grouped by network shape (the weights of a group stack), in first-seen order."""
    groups: dict[tuple[object, ...], list[int]] = {}
    for i, policy in enumerate(policies):
        key = (policy.spec, tuple(type(m) for m in policy.mean_net))
        groups.setdefault(key, []).append(i)
    return list(groups.values())


# --- policies --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StackedPolicies:
    """S policies of one architecture, their weights and frozen normalisers stacked on axis 0.

    `normalize` and `mean_actions` take [S, E, ...] batches (E streams per policy) and give, row by
    row, exactly what `RunningMeanStd.normalize` and `GaussianPolicy.mean_action(batch_invariant=True)`
    give for that policy alone. `stack` refuses policies outside `SUPPORTS` (`PolicySpec`) and
    policies of different specs.
    """

    SUPPORTS: ClassVar[Supports] = Supports("StackedPolicies")

    layers: tuple[tuple[torch.Tensor, torch.Tensor] | nn.Module, ...]
    """(weight [S, 1, out, in], bias [S, 1, out]) per linear layer; parameter-free modules as they are"""
    obs_mean: np.ndarray
    """[S, 1, obs_dim] float64"""
    obs_scale: np.ndarray
    """[S, 1, obs_dim] float64: each normaliser's `scale`, sqrt(var + VAR_EPSILON)"""
    action_std: torch.Tensor
    """[S, 1, act_dim] exp(log_std)"""
    obs_clip: float
    """the policies' `PolicySpec.obs_clip`"""
    _buffers: dict[int, torch.Tensor] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def stack(cls, policies: Sequence[tuple[GaussianPolicy, RunningMeanStd]]) -> StackedPolicies:
        spec = policies[0][0].spec
        cls.SUPPORTS.check(spec)
        if any(policy.spec != spec for policy, _ in policies):
            raise UnsupportedPolicyError("StackedPolicies stacks policies of one PolicySpec")
        nets = [policy.mean_net for policy, _ in policies]
        layers: list[tuple[torch.Tensor, torch.Tensor] | nn.Module] = []
        for position, first in enumerate(nets[0]):
            if isinstance(first, nn.Linear):
                linears = [cast(nn.Linear, net[position]) for net in nets]
                weight = torch.stack([lin.weight.detach() for lin in linears]).unsqueeze(1)
                bias = torch.stack([lin.bias.detach() for lin in linears]).unsqueeze(1)
                layers.append((weight.contiguous(), bias.contiguous()))
            elif any(True for _ in first.parameters()):
                raise TypeError(f"cannot stack a {type(first).__name__} layer with parameters")
            else:
                layers.append(first)
        rms = [r for _, r in policies]
        return cls(
            layers=tuple(layers),
            obs_mean=np.stack([r.mean for r in rms])[:, None, :],
            obs_scale=np.stack([r.scale for r in rms])[:, None, :],
            action_std=torch.stack([p.log_std.detach().exp() for p, _ in policies]).unsqueeze(1),
            obs_clip=spec.obs_clip,
        )

    @property
    def size(self) -> int:
        return int(self.obs_mean.shape[0])

    def normalize(self, obs: np.ndarray) -> torch.Tensor:
        """[S, E, obs_dim] float64 -> clipped standardised float32, as `RunningMeanStd.normalize`."""
        result = standardize(obs, self.obs_mean, self.obs_scale, -self.obs_clip, self.obs_clip)
        return torch.from_numpy(result.astype(np.float32))

    def mean_actions(self, x: torch.Tensor) -> torch.Tensor:
        """[S, E, obs_dim] -> [S, E, act_dim], the batch-invariant forward pass of each policy."""
        for position, layer in enumerate(self.layers):
            if isinstance(layer, tuple):
                weight, bias = layer
                # batch_invariant_forward's elementwise product and last-axis sum, into a reused
                # buffer (a fresh multi-megabyte tensor per step costs page faults)
                shape = (*x.shape[:-1], weight.shape[-2], x.shape[-1])
                product = self._buffers.get(position)
                if product is None or product.shape != shape:
                    product = self._buffers[position] = torch.empty(shape, dtype=x.dtype)
                torch.mul(x.unsqueeze(-2), weight, out=product)
                x = product.sum(-1) + bias
            else:
                x = layer(x)
        return x


# --- env streams -----------------------------------------------------------------------------------


class Streams(Protocol):
    """N env streams stepped together. `obs` [N, obs_dim] holds the observations to act on."""

    num: int
    obs: np.ndarray
    action_low: np.ndarray
    action_high: np.ndarray

    def reset(self, seeds: Sequence[int]) -> None:
        """Start every stream: stream j's env is reset with seed `seeds[j]`."""

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step stream j with row j of clipped `actions` [N, act_dim]: (rewards [N], ended [N]).

        A stream whose episode ended (terminated or truncated) is reset without a seed, and its row
        of `obs` is the new episode's first observation.
        """

    def close(self) -> None: ...


def make_streams(target: str, num: int) -> Streams:
    """`FastStreams` where `workers.fastenv` reproduces `make_env(target)` exactly, else `GymStreams`."""
    env = make_env(target)
    spec = fast_spec(env)
    if spec is not None:
        return FastStreams(env, spec, num)
    return GymStreams([env, *(make_env(target) for _ in range(num - 1))])


def _box(space: gym.Space, what: str) -> gym.spaces.Box:
    if not (isinstance(space, gym.spaces.Box) and len(space.shape) == 1):
        raise TypeError(f"{what} must be a 1-D Box, got {space}")
    return space


class GymStreams:
    """One Gymnasium env per stream, stepped one after the other (any env)."""

    def __init__(self, envs: Sequence[gym.Env]) -> None:
        self.envs = list(envs)
        self.num = len(self.envs)
        obs_space = _box(self.envs[0].observation_space, "observations")
        act_space = _box(self.envs[0].action_space, "actions")
        self.obs = np.zeros((self.num, obs_space.shape[0]), dtype=np.float64)
        self.action_low = act_space.low.astype(np.float64)
        self.action_high = act_space.high.astype(np.float64)
        self._rewards = np.zeros(self.num, dtype=np.float64)
        self._ended = np.zeros(self.num, dtype=bool)

    def reset(self, seeds: Sequence[int]) -> None:
        for j, (env, seed) in enumerate(zip(self.envs, seeds, strict=True)):
            self.obs[j], _ = env.reset(seed=seed)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        for j, env in enumerate(self.envs):
            obs, reward, terminated, truncated, _ = env.step(actions[j])
            self._rewards[j] = reward
            self._ended[j] = terminated or truncated
            if terminated or truncated:
                obs, _ = env.reset()
            self.obs[j] = obs
        return self._rewards, self._ended

    def close(self) -> None:
        for env in self.envs:
            env.close()


class FastStreams:
    """All streams in one `workers.fastenv` batch, stepped in this thread (a job is one CPU).

    The batch shares the env's compiled model, keeps a MjData per stream, and computes Gymnasium's
    observation, reward, termination and time limit for all streams at once, bit-identically
    (tests/test_fastenv.py; tests/test_evaluate.py compares whole evaluations with Gymnasium's).
    """

    def __init__(self, env: gym.Env, spec: FastSpec, num: int) -> None:
        self._env = env
        self.num = num
        act_space = _box(env.action_space, "actions")
        self.action_low = act_space.low.astype(np.float64)
        self.action_high = act_space.high.astype(np.float64)
        self.obs = np.zeros((num, spec.obs_dim), dtype=np.float64)
        self._actions = np.zeros((num, spec.act_dim), dtype=np.float64)
        self._rewards = np.zeros(num, dtype=np.float64)
        self._terminated = np.zeros(num, dtype=bool)
        self._truncated = np.zeros(num, dtype=bool)
        self._ended = np.zeros(num, dtype=bool)
        self.batch = make_batch(
            spec,
            SliceBuffers(
                actions=self._actions,
                obs=self.obs,
                final_obs=np.zeros_like(self.obs),
                rewards=self._rewards,
                terminated=self._terminated,
                truncated=self._truncated,
                dones=self._ended,
            ),
        )

    def reset(self, seeds: Sequence[int]) -> None:
        self.batch.reset(list(seeds))

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        np.copyto(self._actions, actions)
        self.batch.step()
        return self._rewards, self._ended

    def close(self) -> None:
        self._env.close()


# --- the episode loop ------------------------------------------------------------------------------


def run_streams(
    streams: Streams,
    policies: StackedPolicies,
    episodes: int,
    steps_per_seed: int,
    deterministic: bool = True,
) -> list[tuple[EpisodeResult, ...]]:
    """Play stream s * episodes + i (policy s, seed i) for `steps_per_seed` steps; rows per policy."""
    num_policies = policies.size
    if streams.num != num_policies * episodes:
        raise ValueError(f"{streams.num} streams for {num_policies} policies x {episodes} seeds")
    streams.reset([i for _ in range(num_policies) for i in range(episodes)])
    act_dim = policies.action_std.shape[-1]
    obs_dim = streams.obs.shape[1]
    if policies.obs_mean.shape[-1] != obs_dim or streams.action_low.shape[0] != act_dim:
        raise ValueError(
            f"policies are for obs_dim={policies.obs_mean.shape[-1]}, act_dim={act_dim}; the env has "
            f"obs_dim={obs_dim}, act_dim={streams.action_low.shape[0]}"
        )
    # every snapshot alone would draw the same noise from the same seed: draw it once for all
    generator = None if deterministic else torch.Generator().manual_seed(STOCHASTIC_SEED)
    finished: list[list[EpisodeResult]] = [[] for _ in range(streams.num)]
    running_return = np.zeros(streams.num, dtype=np.float64)
    running_length = np.zeros(streams.num, dtype=np.int64)
    clipped = np.zeros((streams.num, act_dim), dtype=np.float64)
    with torch.no_grad():
        for _ in range(steps_per_seed):
            obs = streams.obs.reshape(num_policies, episodes, obs_dim)
            actions = policies.mean_actions(policies.normalize(obs))
            if generator is not None:
                noise = torch.randn((episodes, act_dim), generator=generator)
                actions = actions + policies.action_std * noise
            np.clip(
                actions.numpy().reshape(-1, act_dim), streams.action_low, streams.action_high, out=clipped
            )
            rewards, ended = streams.step(clipped)
            running_return += rewards
            running_length += 1
            for j in np.flatnonzero(ended):
                stream = finished[j]
                seed = int(j % episodes)
                stream.append(
                    EpisodeResult(
                        seed, len(stream), float(running_return[j]), int(running_length[j]), complete=True
                    )
                )
                running_return[j], running_length[j] = 0.0, 0
    rows: list[tuple[EpisodeResult, ...]] = []
    for s in range(num_policies):
        snapshot_rows: list[EpisodeResult] = []
        for i in range(episodes):
            k = s * episodes + i
            stream = finished[k] or [
                EpisodeResult(i, 0, float(running_return[k]), int(running_length[k]), complete=False)
            ]
            snapshot_rows.extend(stream)
        rows.append(tuple(snapshot_rows))
    return rows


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
