"""The scheduler's training actor, light to import: its class (and the evaluation job's entry point)
import nothing heavy until they run, so the scheduler builds its Ray wrappers and starts actors
without importing torch itself, while each worker process imports what it needs."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Protocol

from workers.jobs import InitFrom, IterationResult, SnapshotEvaluation, SnapshotToEvaluate
from workers.node import node_identity

if TYPE_CHECKING:
    from workers.config import TrainConfig


class RunTrainer(Protocol):
    """What a `TrainerHost` needs of the trainer it builds for each run (`Trainer`, or a stand-in)."""

    def run_iterations(self, n: int) -> list[IterationResult]: ...


TrainerFactory = Callable[["TrainConfig", str, "str | None", "InitFrom | None"], RunTrainer]


class TrainerHost:
    """A training actor that trains one run after another in its process (the scheduler's warm pool),
    and between runs may evaluate snapshots (`evaluate`) rather than wait idle.

    Built with its first run (as `Trainer` is: an error there fails the actor's construction);
    `begin` starts the next run in the same process after `end` closed the last one (its env
    processes exit). A run trained here after others is bit-identical to one trained in a fresh
    process: all of a run's randomness comes from its own seeded generators. An error in `begin` is
    raised by the run's first `run_iterations`, so the scheduler sees it where it looks for it.
    `factory` builds each run's trainer (None: `Trainer`).
    """

    def __init__(
        self,
        factory: TrainerFactory | None,
        config: TrainConfig,
        store_url: str,
        resume_uri: str | None = None,
        init: InitFrom | None = None,
    ) -> None:
        if factory is None:
            from workers.train import Trainer

            factory = Trainer
        self.factory: TrainerFactory = factory
        self.error: Exception | None = None
        self.runs = 1
        """runs this process has begun, this one included"""
        self.trainer: RunTrainer | None = self.factory(config, store_url, resume_uri, init)

    def begin(
        self, config: TrainConfig, store_url: str, resume_uri: str | None = None, init: InitFrom | None = None
    ) -> None:
        """Start the next run (never raises: see the class)."""
        self.end()
        self.runs += 1
        try:
            self.trainer = self.factory(config, store_url, resume_uri, init)
        except Exception as exc:
            self.error = exc

    def run_iterations(self, n: int) -> list[IterationResult]:
        if self.error is not None:
            raise self.error
        if self.trainer is None:
            raise RuntimeError("no run on this training actor: its last run ended")
        return self.trainer.run_iterations(n)

    def end(self) -> None:
        """Close the current run's trainer, if any (never raises: the actor stays usable)."""
        trainer, self.trainer, self.error = self.trainer, None, None
        close = getattr(trainer, "close", None)
        if close is not None:
            try:
                close()
            except Exception:
                pass

    def evaluate(
        self,
        store_url: str,
        snapshots: Sequence[SnapshotToEvaluate],
        target: str,
        episodes: int,
        steps_per_seed: int,
        deterministic: bool = True,
    ) -> list[SnapshotEvaluation]:
        """An evaluation batch in this process, between runs (`workers.evaluate.evaluate`: the same
        results as in a process of its own; it leaves the process's torch threads as it found them)."""
        return evaluate(store_url, snapshots, target, episodes, steps_per_seed, deterministic)

    def node(self) -> str:
        return node_identity()

    def pid(self) -> int:
        return os.getpid()


def evaluate(
    store_url: str,
    snapshots: Sequence[SnapshotToEvaluate],
    target: str,
    episodes: int,
    steps_per_seed: int,
    deterministic: bool = True,
) -> list[SnapshotEvaluation]:
    """The evaluation job (`workers.evaluate.evaluate`), imported where it runs."""
    from workers.evaluate import evaluate as run

    return run(store_url, snapshots, target, episodes, steps_per_seed, deterministic)
