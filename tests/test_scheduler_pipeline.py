"""The scheduler keeps a training actor's next call queued, so the actor never waits on the scheduler.

The backend is replaced by a fake that runs an actor's calls in the order they were made (as Ray does
for an actor's calls from one caller), so the tests see exactly which calls were queued when.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import text

from db.session import Database
from orchestrator.experiments import record_grid
from orchestrator.grid.spec import load_grid
from orchestrator.scheduler import Future, Scheduler
from orchestrator.settings import Settings
from workers.jobs import IterationResult

GRID = """
name: pipeline
source: hopper
train:
  algorithm: ppo
  seed: 0
  num_envs: 2
  horizon: 64
  total_timesteps: 512
evaluate:
  episodes: 1
  steps_per_seed: 10
  targets: [hopper]
"""
ITERATIONS = 4  # 512 steps / (2 envs x 64)


class ActorDied(RuntimeError):
    pass


class FakeRef:
    def __init__(self, actor: FakeActor, index: int) -> None:
        self.actor, self.index = actor, index

    def result(self) -> list[IterationResult]:
        if self.actor.killed or self.index == self.actor.dies_at:
            raise ActorDied("the actor died")
        iteration = self.actor.resumed_at + self.index + 1
        return [IterationResult(iteration, iteration * 128, {"train_return": float(iteration)}, ())]


class FakeActor:
    def __init__(self, resumed_at: int, dies_at: int | None) -> None:
        self.resumed_at, self.dies_at = resumed_at, dies_at
        self.calls: list[FakeRef] = []
        self.log: list[str] = []
        """every call made to the actor, in order"""
        self.killed = False


class FakeBackend:
    """The backend's training half: an actor's calls are recorded in the order they are made."""

    def __init__(self, dies_at: list[int | None]) -> None:
        self.dies_at = dies_at
        self.actors: list[FakeActor] = []

    def start_trainer(
        self, config: Any, store_url: str, resume_uri: str | None, init: Any = None
    ) -> FakeActor:
        actor = FakeActor(0, self.dies_at[len(self.actors)])
        self.actors.append(actor)
        return actor

    def run_iteration(self, actor: FakeActor) -> Future[list[IterationResult]]:
        ref = FakeRef(actor, len(actor.calls))
        actor.calls.append(ref)
        actor.log.append("run_iterations")
        return Future(ref)

    def node_of(self, actor: FakeActor) -> Future[str]:
        actor.log.append("node")
        return Future("node-a")

    def result(self, future: Future[Any], timeout: float | None = None) -> Any:
        ref = future.ref
        return ref.result() if isinstance(ref, FakeRef) else ref

    def kill(self, actor: FakeActor) -> None:
        actor.killed = True

    # no pool: a finished run's actor is stopped, as a failed one is
    def release(self, actor: FakeActor) -> None:
        self.kill(actor)

    def idle_trainers(self) -> int:
        return 0

    def retire_idle(self, count: int | None = None, *, idle_for_s: float = 0.0) -> int:
        return 0


class Quiet:
    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


@pytest.fixture
def scheduler(workdir: Path) -> Scheduler:
    (workdir / "grid.yaml").write_text(GRID)
    settings = Settings.resolve()
    db = Database(settings.db_url)
    record_grid(db, load_grid(workdir / "grid.yaml"))
    sched = Scheduler(db, settings, "pipeline", display=Quiet())
    sched._load()
    yield sched
    db.dispose()


def drive(sched: Scheduler, actor_cls: FakeBackend) -> list[tuple[int, int, int]]:
    """Start the run and hand every result back as Ray would; returns, per recorded result,
    (actor, iteration, calls made to that actor by then)."""
    recorded: list[tuple[int, int, int]] = []
    record = sched.recorder.record_iterations

    def spy(run_id: int, results: list[IterationResult], node: str | None) -> Any:
        actor = actor_cls.actors[-1]
        recorded.append((len(actor_cls.actors) - 1, results[-1].iteration, len(actor.calls)))
        return record(run_id, results, node)

    sched.recorder.record_iterations = spy  # type: ignore[method-assign]
    sched.backend = actor_cls  # type: ignore[assignment]
    assert sched._start_run(sched.jobs.pending_runs.popleft())
    while sched.jobs.training:
        future, job = next(iter(sched.jobs.training.items()))
        del sched.jobs.training[future]
        sched._on_training_result(job)
    return recorded


def test_next_iteration_is_queued_before_a_result_is_written(scheduler: Scheduler) -> None:
    actors = FakeBackend(dies_at=[None])
    recorded = drive(scheduler, actors)
    # when iteration k is written, the calls for k+1 and k+2 are on the actor already (none past the end)
    assert recorded == [(0, 1, 3), (0, 2, 4), (0, 3, 4), (0, 4, 4)]
    (actor,) = actors.actors
    assert len(actor.calls) == ITERATIONS and actor.killed  # finished, no call past the last iteration
    # the scheduler waits for `node` with the first result: it must not queue behind a second iteration
    assert actor.log[:3] == ["run_iterations", "node", "run_iterations"]
    with scheduler.db.session() as s:
        iterations = s.execute(text("SELECT iteration FROM train_metrics ORDER BY iteration")).scalars().all()
        status = s.execute(text("SELECT status FROM runs")).scalar_one()
    assert iterations == [1, 2, 3, 4]
    assert status.lower() == "finished"


def test_a_dead_actor_s_queued_call_is_dropped_and_the_run_restarts(scheduler: Scheduler) -> None:
    actors = FakeBackend(dies_at=[1, None])  # the first actor dies in its second iteration
    recorded = drive(scheduler, actors)
    # no snapshot was written, so the new actor starts over; nothing of the dead one's third call
    assert recorded == [(0, 1, 3), (1, 1, 3), (1, 2, 4), (1, 3, 4), (1, 4, 4)]
    with scheduler.db.session() as s:
        iterations = s.execute(text("SELECT iteration FROM train_metrics ORDER BY iteration")).scalars().all()
        attempts = s.execute(text("SELECT attempts FROM runs")).scalar_one()
    assert iterations == [1, 2, 3, 4]
    assert attempts == 2
