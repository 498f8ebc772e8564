"""PostgreSQL restarted mid-experiment (stopped hard, back after a few seconds): the scheduler's writes
wait for it, and the experiment finishes with every row once."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from services import PostgresServer
from sqlalchemy import text

from db.session import Database
from orchestrator.experiments import record_grid
from orchestrator.grid.spec import load_grid
from orchestrator.scheduler import Scheduler
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.settings import Settings

GRID = """
name: restart
source: hopper
train:
  algorithm: ppo
  seed: [0, 1]
  num_envs: 2
  horizon: 32
  batch_size: 32
  epochs: 1
  total_timesteps: 512
  snapshot_every: 1
evaluate:
  episodes: 2
  steps_per_seed: 10
  batch: 2
  targets: [hopper, {env: hopper, torso_mass: 6}]
"""
RUNS, ITERATIONS, TARGETS, EPISODES = 2, 8, 2, 2  # 512 steps / (2 envs x 32)


class Quiet:
    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


def _count(url: str, sql: str) -> int:
    database = Database(url, create=False)
    try:
        with database.session() as s:
            return int(s.execute(text(sql)).scalar_one())
    finally:
        database.dispose()


def _restart_after_first_snapshot(postgres: PostgresServer, url: str, down_s: float) -> None:
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        try:
            if _count(url, "SELECT count(*) FROM snapshots") >= 1:
                break
        except Exception:
            pass
        time.sleep(0.05)
    postgres.stop()  # immediate: connections are cut as in a crash
    time.sleep(down_s)
    postgres.start()


def test_a_postgres_restart_mid_experiment_loses_and_duplicates_nothing(
    postgres: PostgresServer, workdir: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    url = postgres.new_database()
    monkeypatch.setenv("ORCH_DB_URL", url)
    settings = Settings.resolve()
    db = Database(url)
    (workdir / "grid.yaml").write_text(GRID)
    record_grid(db, load_grid(workdir / "grid.yaml"))
    caplog.set_level(logging.WARNING, logger="orch.db")
    restart = threading.Thread(target=_restart_after_first_snapshot, args=(postgres, url, 3.0), daemon=True)
    restart.start()
    try:
        status = Scheduler(db, settings, "restart", display=Quiet(), backend=InProcessBackend(cpus=2)).run()
    finally:
        restart.join(60)
        db.dispose()
    assert any("database unavailable" in r.getMessage() for r in caplog.records), "the restart hit no write"
    assert status == "finished"
    snapshots = RUNS * ITERATIONS
    assert _count(url, "SELECT count(*) FROM runs WHERE status = 'finished'") == RUNS
    assert _count(url, "SELECT count(*) FROM train_metrics") == RUNS * ITERATIONS
    assert _count(url, "SELECT count(*) FROM snapshots") == snapshots
    assert _count(url, "SELECT count(*) FROM evaluations") == snapshots * TARGETS
    assert _count(url, "SELECT count(*) FROM episodes") >= snapshots * TARGETS * EPISODES
    assert _count(url, "SELECT count(*) FROM evaluations v WHERE NOT EXISTS "
                  "(SELECT 1 FROM episodes e WHERE e.evaluation_id = v.id)") == 0  # fmt: skip
