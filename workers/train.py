"""The training job: runs one configuration, writes its snapshots to the store, reports results.

Usable without Ray: `train(TrainConfig(...), "file:///tmp/store")`. The job never opens the database;
whoever runs it records the returned `IterationResult`s (`workers.jobs`). The scheduler's training
actor, one process that trains run after run (its imports paid once), is `workers.host.TrainerHost`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence

import torch

from db.store import SnapshotStore
from workers.algos import Algorithm, PhaseMetrics
from workers.config import (
    TrainConfig,
    with_added_defaults,
)
from workers.errors import NonFiniteError
from workers.jobs import InitFrom, IterationResult, SnapshotRecord
from workers.snapshot import write_snapshot

FINITE_METRICS = ("policy_loss", "value_loss", "entropy", "approx_kl")
"""metrics that a sound update keeps finite; a NaN or inf one ends the run with NonFiniteError"""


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
    Without it, `init` starts the run from another run's snapshot (`workers.finetune`); a resumed
    fine-tuned run continues from its own snapshots, so `init` is then not read.
    """

    def __init__(
        self,
        config: TrainConfig,
        store_url: str,
        resume_uri: str | None = None,
        init: InitFrom | None = None,
    ) -> None:
        torch.set_num_threads(1)
        self.config = config
        self.store = SnapshotStore(store_url)
        self.total_iterations = config.iterations
        self.algorithm = make_algorithm(config, self.store)
        try:
            if resume_uri is not None:
                self._resume(resume_uri)
            elif init is not None:
                self._start_from(init)
        except BaseException:
            self.algorithm.close()
            raise

    def _resume(self, uri: str) -> None:
        tensors, metadata = self.store.get_tensors(uri)
        saved = with_added_defaults(json.loads(metadata.get("config", "{}")))
        current = dataclasses.asdict(self.config)
        differing = sorted(k for k in current.keys() | saved.keys() if saved.get(k) != current.get(k))
        if differing:
            key = differing[0]
            raise ValueError(
                f"cannot resume from {uri}: it was trained with {key}={saved.get(key)!r}, "
                f"this config has {key}={current.get(key)!r}"
            )
        self.algorithm.load_state(tensors, metadata)

    def _start_from(self, init: InitFrom) -> None:
        tensors, metadata = self.store.get_tensors(init.uri)
        self.algorithm.load_start(tensors, metadata, fresh_optimizer=init.fresh_optimizer)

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
