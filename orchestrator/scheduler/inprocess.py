"""A backend that runs every job in this process, for tests: no Ray, the same event loop.

Calls run lazily, when the scheduler waits for them, oldest first, an actor's in the order they were
queued (as Ray runs an actor's calls from one caller), so a test sees exactly which calls were queued
when. By default the real `Trainer` and `evaluate` run; `trainer_factory` and `evaluate_fn` swap in
scripted fakes. Actors are pooled as the Ray backend pools them (`reuse_trainers=False`: a fresh one
per run): a released actor takes the next run, which it builds at its next call ("begin"), or runs a
lent evaluation as one of its calls ("evaluate").
"""

from __future__ import annotations

import itertools
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, TypeVar

from orchestrator.scheduler.backend import Future, TrainerHandle

if TYPE_CHECKING:  # annotations only
    from workers.config import TrainConfig
    from workers.jobs import InitFrom, IterationResult, SnapshotEvaluation, SnapshotToEvaluate

T = TypeVar("T")

NODE = "in-process"


class TrainerLike(Protocol):
    def run_iterations(self, n: int) -> list[IterationResult]: ...


TrainerFactory = Callable[["TrainConfig", str, "str | None"], TrainerLike]
EvaluateFn = Callable[..., "list[SnapshotEvaluation]"]


class _Call:
    """One queued call: run at most once; its value or its error kept."""

    made = itertools.count()

    def __init__(self, fn: Callable[[], object], actor: InProcessTrainer | None) -> None:
        self.fn, self.actor = fn, actor
        self.order = next(self.made)
        self.done = False
        self.value: object = None
        self.error: BaseException | None = None

    def run(self) -> None:
        if self.done:
            return
        if self.actor is not None and self.actor.killed:
            self.error = RuntimeError("the actor was killed")
        else:
            try:
                self.value = self.fn()
            except Exception as exc:
                self.error = exc
        self.done = True


@dataclass(eq=False)
class InProcessTrainer:
    """A training actor: its trainer (built at its first call, as an actor's constructor runs first)."""

    make: Callable[[], TrainerLike]
    trainer: TrainerLike | None = None
    queue: deque[_Call] = field(default_factory=deque)
    killed: bool = False
    calls: list[str] = field(default_factory=list)
    """the name of every call queued on the actor, in order"""
    runs: int = 1
    """runs given to this actor, the current one included"""
    idle_since: float | None = None
    """when it was released (None: it has a run)"""

    def run_until(self, call: _Call) -> None:
        while not call.done and self.queue:
            self.queue.popleft().run()
        call.run()


class InProcessBackend:
    def __init__(
        self,
        *,
        cpus: float = 2.0,
        trainer_factory: TrainerFactory | None = None,
        evaluate_fn: EvaluateFn | None = None,
        reuse_trainers: bool = True,
    ) -> None:
        self.cpus = cpus
        self.trainer_factory = trainer_factory
        self.evaluate_fn = evaluate_fn
        self.reuse_trainers = reuse_trainers
        self.trainers: list[InProcessTrainer] = []
        """every actor started, in order (a reused one once)"""
        self.idle: list[InProcessTrainer] = []
        """released actors, oldest first"""
        self.cancelled: list[Future[object]] = []
        self.lent: dict[_Call, InProcessTrainer] = {}
        """the evaluations running on actors of the pool, and their actors"""

    def start(self) -> float:
        return self.cpus

    def shutdown(self) -> None:
        for actor in self.trainers:
            self.kill(actor)

    def start_trainer(
        self, config: TrainConfig, store_url: str, resume_uri: str | None, init: InitFrom | None = None
    ) -> TrainerHandle:
        factory = self.trainer_factory
        if factory is None:
            from workers.train import Trainer

            factory = Trainer
        args = (config, store_url, resume_uri) if init is None else (config, store_url, resume_uri, init)
        chosen = factory

        def make() -> TrainerLike:
            return chosen(*args)

        if self.idle:
            actor = self.idle.pop()  # the most recently released, as the Ray backend takes
            actor.make, actor.trainer, actor.idle_since = make, None, None
            actor.runs += 1
            actor.calls.append("begin")
            return actor
        actor = InProcessTrainer(make=make)
        self.trainers.append(actor)
        return actor

    def release(self, trainer: TrainerHandle) -> None:
        actor = _actor(trainer)
        if not self.reuse_trainers:
            self.kill(actor)
            return
        _close(actor)  # Ray's actor closes it in a queued call; nothing is queued here behind it
        actor.idle_since = time.monotonic()
        self.idle.append(actor)

    def idle_trainers(self) -> int:
        return len(self.idle)

    def retire_idle(self, count: int | None = None, *, idle_for_s: float = 0.0) -> int:
        now = time.monotonic()
        due = [a for a in self.idle if a.idle_since is not None and now - a.idle_since >= idle_for_s]
        due = due if count is None else due[:count]
        for actor in due:
            self.kill(actor)
        return len(due)

    def _queue(self, actor: InProcessTrainer, name: str, fn: Callable[[], object]) -> _Call:
        call = _Call(fn, actor)
        actor.queue.append(call)
        actor.calls.append(name)
        return call

    def run_iteration(self, trainer: TrainerHandle) -> Future[list[IterationResult]]:
        actor = _actor(trainer)

        def iterate() -> list[IterationResult]:
            if actor.trainer is None:
                actor.trainer = actor.make()
            return actor.trainer.run_iterations(1)

        return Future(self._queue(actor, "run_iterations", iterate))

    def node_of(self, trainer: TrainerHandle) -> Future[str]:
        return Future(self._queue(_actor(trainer), "node", lambda: NODE))

    def submit_evaluation(
        self,
        store_url: str,
        snapshots: Sequence[SnapshotToEvaluate],
        target: str,
        episodes: int,
        steps_per_seed: int,
        deterministic: bool,
        on_idle_trainer: bool = False,
    ) -> Future[list[SnapshotEvaluation]]:
        fn = self.evaluate_fn
        if fn is None:
            from workers.evaluate import evaluate

            fn = evaluate
        chosen = fn
        items = list(snapshots)

        def run() -> list[SnapshotEvaluation]:
            return chosen(store_url, items, target, episodes, steps_per_seed, deterministic)

        if not (on_idle_trainer and self.idle):
            return Future(_Call(run, None))
        actor = self.idle.pop()  # the most recently released, as the Ray backend takes
        actor.idle_since = None
        call = self._queue(actor, "evaluate", run)
        self.lent[call] = actor
        return Future(call, lent=True)

    def wait(self, futures: Sequence[Future[object]], timeout: float) -> list[Future[object]]:
        """The oldest of `futures`, run (an actor's calls queued before it run first): calls finish in the
        order they were made, as they would on a machine with a CPU per job."""
        if not futures:
            return []
        oldest = min(futures, key=lambda f: _call(f).order)
        self._run(_call(oldest))
        return [oldest]

    def _run(self, call: _Call) -> None:
        if call.actor is not None:
            call.actor.run_until(call)
        else:
            call.run()

    def result(self, future: Future[T], timeout: float | None = None) -> T:
        call = _call(future)
        self._run(call)
        if (actor := self.lent.pop(call, None)) is not None:
            if call.error is not None:
                self.kill(actor)
            else:
                actor.idle_since = time.monotonic()
                self.idle.append(actor)
        if call.error is not None:
            raise call.error
        return call.value  # type: ignore[return-value]

    def kill(self, trainer: TrainerHandle) -> None:
        actor = _actor(trainer)
        actor.killed = True
        if actor in self.idle:
            self.idle.remove(actor)
        self.lent = {call: a for call, a in self.lent.items() if a is not actor}
        _close(actor)

    def cancel(self, future: Future[object]) -> None:
        self.cancelled.append(future)
        if (actor := self.lent.pop(_call(future), None)) is not None:
            self.kill(actor)

    def node(self) -> str:
        return NODE

    def alive(self) -> bool:
        return True


def _close(actor: InProcessTrainer) -> None:
    """Close the actor's current trainer, if it built one."""
    close = getattr(actor.trainer, "close", None)
    if close is not None:
        close()
    actor.trainer = None


def _actor(trainer: TrainerHandle) -> InProcessTrainer:
    assert isinstance(trainer, InProcessTrainer), "a handle from another backend"
    return trainer


def _call(future: Future[object]) -> _Call:
    assert isinstance(future.ref, _Call), "a future from another backend"
    return future.ref
