"""The whole event loop without Ray: the in-process backend runs the real training and evaluation jobs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import text

from db.session import Database
from orchestrator.experiments import record_grid
from orchestrator.grid.spec import load_grid
from orchestrator.scheduler import Scheduler
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.settings import Settings

GRID = """
name: {name}
source: hopper
train:
  algorithm: ppo
  seed: [0, 1]
  num_envs: 2
  horizon: 32
  batch_size: 32
  epochs: 1
  total_timesteps: 128
  snapshot_every: 1
evaluate:
  episodes: 1
  steps_per_seed: 10
  batch: 3
  targets: [hopper, {{env: hopper, torso_mass: 6}}]
"""


class Quiet:
    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


@pytest.fixture
def setup(workdir: Path) -> tuple[Database, Settings]:
    settings = Settings.resolve()
    db = Database(settings.db_url)
    (workdir / "grid.yaml").write_text(GRID.format(name="inproc"))
    record_grid(db, load_grid(workdir / "grid.yaml"))
    yield db, settings
    db.dispose()


def count(db: Database, sql: str) -> Any:
    with db.session() as s:
        return s.execute(text(sql)).scalar_one()


def test_the_loop_trains_and_evaluates_every_snapshot_in_process(setup: tuple[Database, Settings]) -> None:
    db, settings = setup
    backend = InProcessBackend(cpus=2)
    status = Scheduler(db, settings, "inproc", display=Quiet(), backend=backend).run()
    assert status == "finished"
    assert count(db, "SELECT count(*) FROM train_metrics") == 4  # 2 runs x 2 iterations
    assert count(db, "SELECT count(*) FROM snapshots") == 4
    assert count(db, "SELECT count(*) FROM evaluations") == 8  # x 2 targets
    assert count(db, "SELECT count(*) FROM runs WHERE status = 'finished' AND attempts = 1") == 2
    assert count(db, "SELECT count(DISTINCT node) FROM runs") == 1
    # each actor had its second iteration queued behind its first, and nothing past its last but the
    # evaluations it was lent once its run had ended
    for actor in backend.trainers:
        assert actor.calls[:3] == ["run_iterations", "node", "run_iterations"]
        assert set(actor.calls[3:]) <= {"evaluate"}
    assert sum(a.calls.count("evaluate") for a in backend.trainers) >= 1
    assert all(a.killed for a in backend.trainers)


def test_a_failing_job_is_retried_then_the_run_fails(setup: tuple[Database, Settings]) -> None:
    db, settings = setup

    class Broken:
        def __init__(self, *args: object) -> None:
            raise RuntimeError("no such thing")

    backend = InProcessBackend(cpus=2, trainer_factory=Broken)
    status = Scheduler(db, settings, "inproc", display=Quiet(), backend=backend).run()
    assert status == "failed"
    assert count(db, "SELECT count(*) FROM runs WHERE status = 'failed' AND attempts = 3") == 2
    assert "no such thing" in count(db, "SELECT error FROM runs LIMIT 1")
