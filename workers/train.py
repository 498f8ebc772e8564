"""The training job: runs one configuration, writes its snapshots to the store, reports results.

Usable without Ray: `train(TrainConfig(...), "file:///tmp/store")`. The job never opens the database;
whoever runs it records the returned `IterationResult`s.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from db.store import SnapshotStore
from workers.algos import Algorithm, PhaseMetrics
from workers.errors import NonFiniteError
from workers.snapshot import write_snapshot

ALGORITHMS = ("ppo", "rarl", "sc-rarl", "acc-rarl")
RARL_ALGORITHMS = ("rarl", "sc-rarl", "acc-rarl")
IMPLEMENTED_ALGORITHMS = ALGORITHMS
"""what `make_algorithm` can build; grid validation refuses the others"""
SCHEDULES = ("constant", "linear")
CURRICULA = ("none", "last_t", "ps")
PROTAGONIST = "protagonist"
FINITE_METRICS = ("policy_loss", "value_loss", "entropy", "approx_kl")
"""metrics that a sound update keeps finite; a NaN or inf one ends the run with NonFiniteError"""


@dataclass(frozen=True)
class TrainConfig:
    """One training run (thesis Table 5.1); every field is a grid key."""

    source: str = "hopper"
    """source env name, e.g. hopper or hopper?torso_mass=6"""
    algorithm: str = "ppo"
    """ppo | rarl | sc-rarl | acc-rarl"""
    seed: int = 0
    """seed of the networks, the sampling and (seed + i) of env i"""
    clip: float = 0.2
    """PPO clipping parameter epsilon (strict clipping: down to 0.01)"""
    clip_schedule: str = "constant"
    """constant | linear (clip decays with the lr multiplier 1 - (iteration - 1) / iterations)"""
    lr: float = 3e-4
    """Adam step size"""
    lr_schedule: str = "constant"
    """constant | linear (decays to 1/iterations of lr at the last iteration)"""
    num_envs: int = 16
    """number of seeded envs sampled in parallel (the thesis's 16 processes)"""
    horizon: int = 2048
    """steps per env per iteration"""
    batch_size: int = 64
    """minibatch size per env: a gradient step uses batch_size * num_envs samples"""
    epochs: int = 10
    """passes over each iteration's samples"""
    gamma: float = 0.99
    """discount"""
    lam: float = 0.95
    """GAE lambda"""
    entropy_coef: float = 0.0
    """entropy bonus coefficient of the protagonist"""
    vf_coef: float = 1.0
    """value loss coefficient (ppo1: 1)"""
    total_timesteps: int = 1_000_000
    """env steps to train for, over all envs"""
    snapshot_every: int = 10
    """iterations between snapshots (the last iteration is always snapshotted)"""
    adversary_entropy_coef: float = 0.0
    """entropy bonus coefficient of the adversary (RARL family)"""
    iterations_pro: int = 1
    """protagonist iterations per RARL round"""
    iterations_adv: int = 1
    """adversary iterations per RARL round"""
    adversary_max_force: float | None = None
    """bound on the adversary's force; None: the env's default"""
    curriculum: str = "none"
    """adversary of the protagonist's rollouts: none (the current one), last_t (uniform over the last
    curriculum_last_t adversaries) or ps (PS-Curriculum); see docs/rarl.md"""
    curriculum_last_t: int = 10
    """T of the last-T-adversaries curriculum"""
    chi: float = 0.5
    """chi of the PS-Curriculum: the adversary of iteration ~ Uniform(chi * v, v), v the newest one"""

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {', '.join(ALGORITHMS)}; got {self.algorithm!r}")
        for name in ("clip_schedule", "lr_schedule"):
            if getattr(self, name) not in SCHEDULES:
                raise ValueError(f"{name} must be one of {', '.join(SCHEDULES)}; got {getattr(self, name)!r}")
        if self.curriculum not in CURRICULA:
            raise ValueError(f"curriculum must be one of {', '.join(CURRICULA)}; got {self.curriculum!r}")
        for name in (
            "num_envs",
            "horizon",
            "batch_size",
            "epochs",
            "total_timesteps",
            "snapshot_every",
            "iterations_pro",
            "iterations_adv",
            "curriculum_last_t",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1; got {getattr(self, name)}")
        for name in ("entropy_coef", "adversary_entropy_coef", "vf_coef"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0; got {getattr(self, name)}")
        if not 0 < self.chi <= 1:
            raise ValueError(f"chi must be in (0, 1]; got {self.chi}")
        if self.adversary_max_force is not None and not self.adversary_max_force > 0:
            raise ValueError(f"adversary_max_force must be positive or None; got {self.adversary_max_force}")
        for name in ("clip", "lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive; got {getattr(self, name)}")
        for name in ("gamma", "lam"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1]; got {getattr(self, name)}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        """Build from a mapping of field names; an unknown key is a TypeError naming it."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(fields))
        if unknown:
            raise TypeError(f"unknown training config key {unknown[0]!r} (known: {', '.join(fields)})")
        # YAML writes 1 for 1.0; a float field takes an int.
        values = {
            k: float(v) if fields[k].type in ("float", "float | None") and type(v) is int else v
            for k, v in d.items()
        }
        return cls(**values)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @property
    def is_rarl(self) -> bool:
        return self.algorithm in RARL_ALGORITHMS

    @property
    def iteration_timesteps(self) -> int:
        """env steps one training iteration takes: an RARL iteration is iterations_pro protagonist
        rollouts and iterations_adv adversary rollouts"""
        rollouts = self.iterations_pro + self.iterations_adv if self.is_rarl else 1
        return self.num_envs * self.horizon * rollouts

    @property
    def iterations(self) -> int:
        return math.ceil(self.total_timesteps / self.iteration_timesteps)


@dataclass(frozen=True)
class SnapshotRecord:
    role: str
    iteration: int
    timesteps: int
    train_return: float | None
    uri: str
    sha256: str
    bytes: int


@dataclass(frozen=True)
class IterationResult:
    iteration: int
    timesteps: int
    metrics: dict[str, float]
    snapshots: tuple[SnapshotRecord, ...]
    phase: str = PROTAGONIST
    """whose update these metrics describe: one train_metrics row per (iteration, phase)"""


def make_algorithm(config: TrainConfig, store: SnapshotStore | None = None) -> Algorithm:
    """The one place that maps `config.algorithm` to an implementation.

    `store` is where RARL curricula keep their past adversaries (in memory when None).
    """
    if config.algorithm == "ppo":
        from workers.algos.ppo import PPO

        return PPO(config)
    if config.is_rarl:
        from workers.algos.rarl import RARL

        return RARL(config, store)
    raise NotImplementedError(f"algorithm {config.algorithm!r} is not implemented yet")


class Trainer:
    """Runs a configuration iteration by iteration (numbered 1..total_iterations).

    A snapshot of each of the algorithm's roles is written at every iteration that is a multiple of
    `snapshot_every`, and at the last one. With `resume_uri` (a protagonist snapshot of the same
    config) training continues after that snapshot's iteration; the envs start fresh episodes.
    """

    def __init__(self, config: TrainConfig, store_url: str, resume_uri: str | None = None) -> None:
        torch.set_num_threads(1)
        self.config = config
        self.store = SnapshotStore(store_url)
        self.total_iterations = config.iterations
        self.algorithm = make_algorithm(config, self.store)
        if resume_uri is not None:
            try:
                self._resume(resume_uri)
            except BaseException:
                self.algorithm.close()
                raise

    def _resume(self, uri: str) -> None:
        tensors, metadata = self.store.get_tensors(uri)
        saved = json.loads(metadata.get("config", "{}"))
        current = dataclasses.asdict(self.config)
        differing = sorted(k for k in current.keys() | saved.keys() if saved.get(k) != current.get(k))
        if differing:
            key = differing[0]
            raise ValueError(
                f"cannot resume from {uri}: it was trained with {key}={saved.get(key)!r}, "
                f"this config has {key}={current.get(key)!r}"
            )
        self.algorithm.load_state(tensors, metadata)

    @property
    def iteration(self) -> int:
        return self.algorithm.iteration

    @property
    def done(self) -> bool:
        return self.iteration >= self.total_iterations

    def run_iterations(self, n: int) -> list[IterationResult]:
        """Run up to `n` more iterations (fewer if training ends first).

        Each iteration gives one result per phase, in order, all with the iteration's number; the
        snapshots ride on its last phase's result. `steps_per_s` is the whole iteration's.
        """
        results = []
        for _ in range(n):
            if self.done:
                break
            timesteps_before = self.algorithm.timesteps
            started = time.perf_counter()
            phases = self.algorithm.iterate()
            elapsed = time.perf_counter() - started
            steps_per_s = (self.algorithm.timesteps - timesteps_before) / elapsed
            for phase in phases:
                phase.metrics["steps_per_s"] = steps_per_s
                check_finite_metrics(self.iteration, phase)
            snapshots = self._write_snapshots(phases) if self._snapshot_due() else ()
            for i, phase in enumerate(phases):
                results.append(
                    IterationResult(
                        self.iteration,
                        phase.timesteps,
                        phase.metrics,
                        snapshots if i == len(phases) - 1 else (),
                        phase=phase.phase,
                    )
                )
        return results

    def _snapshot_due(self) -> bool:
        return self.iteration % self.config.snapshot_every == 0 or self.done

    def _write_snapshots(self, phases: Sequence[PhaseMetrics]) -> tuple[SnapshotRecord, ...]:
        """One snapshot per role; its train_return is the env return of the phase named after it."""
        metrics_of = {phase.phase: phase.metrics for phase in phases}
        records = []
        for role in self.algorithm.roles:
            tensors, metadata = self.algorithm.state_tensors(role)
            check_finite_tensors(self.iteration, role, tensors)
            stored = write_snapshot(self.store, tensors, metadata)
            train_return = metrics_of.get(role, {}).get("train_return", math.nan)
            records.append(
                SnapshotRecord(
                    role=role,
                    iteration=self.iteration,
                    timesteps=self.algorithm.timesteps,
                    train_return=None if math.isnan(train_return) else float(train_return),
                    uri=stored.uri,
                    sha256=stored.sha256,
                    bytes=stored.bytes,
                )
            )
        return tuple(records)

    def close(self) -> None:
        self.algorithm.close()

    def __enter__(self) -> Trainer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def check_finite_metrics(iteration: int, phase: PhaseMetrics) -> None:
    for name in FINITE_METRICS:
        value = phase.metrics.get(name)
        if value is not None and not math.isfinite(value):
            raise NonFiniteError(
                f"training diverged at iteration {iteration}: the {phase.phase}'s {name} is {value}"
            )


def check_finite_tensors(iteration: int, role: str, tensors: Mapping[str, torch.Tensor]) -> None:
    """No snapshot with a NaN or infinite parameter (or normaliser statistic) is written."""
    for name, tensor in tensors.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise NonFiniteError(
                f"training diverged at iteration {iteration}: the {role}'s {name} is not finite"
            )


def train(
    config: TrainConfig,
    store_url: str,
    on_iteration: Callable[[IterationResult], None] | None = None,
) -> list[IterationResult]:
    """Train `config` to the end; `on_iteration` is called with each result as it is made."""
    results = []
    with Trainer(config, store_url) as trainer:
        while not trainer.done:
            for result in trainer.run_iterations(1):
                results.append(result)
                if on_iteration is not None:
                    on_iteration(result)
    return results
