"""Faults in results, through the whole event loop in process: each is recorded with its reason, the
experiment goes on, and nothing is retried that would fail the same way again."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
import torch
from sqlalchemy import text

import workers.evaluate
from db.queries import experiment_summaries
from db.session import Database
from db.store import SnapshotStore
from orchestrator.experiments import record_grid, retrain_run
from orchestrator.grid.spec import load_grid
from orchestrator.scheduler import Scheduler
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.settings import Settings
from workers.config import TrainConfig
from workers.envs import make
from workers.train import Trainer

GRID = """
name: faults
source: hopper
train:
  algorithm: ppo
  seed: [0, 1]
  num_envs: 2
  horizon: 32
  batch_size: 32
  epochs: 1
  total_timesteps: {steps}
  snapshot_every: 1
evaluate:
  episodes: 1
  steps_per_seed: 10
  batch: 8
  targets: [hopper, {{env: hopper, torso_mass: 6}}]
"""


class Messages:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def message(self, text: str) -> None:
        self.lines.append(text)

    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


@pytest.fixture
def setup(workdir: Path) -> tuple[Database, Settings]:
    return grid(workdir, steps=128)  # 2 iterations of 2 envs x 32 steps


def grid(workdir: Path, steps: int) -> tuple[Database, Settings]:
    settings = Settings.resolve()
    db = Database(settings.db_url)
    (workdir / "grid.yaml").write_text(GRID.format(steps=steps))
    record_grid(db, load_grid(workdir / "grid.yaml"))
    return db, settings


def rows(db: Database, sql: str) -> list[tuple[Any, ...]]:
    with db.session() as s:
        return [tuple(r) for r in s.execute(text(sql)).all()]


def run(db: Database, settings: Settings, backend: InProcessBackend, display: Messages | None = None) -> str:
    return Scheduler(db, settings, "faults", display=display or Messages(), backend=backend).run()


def corrupt(uri: str) -> None:
    path = Path(uri.removeprefix("file://"))
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))


def test_non_finite_returns_are_recorded_and_the_experiment_finishes(
    setup: tuple[Database, Settings], monkeypatch: pytest.MonkeyPatch
) -> None:
    db, settings = setup

    def nan_rewards_on_heavy_hoppers(name: str) -> gym.Env:
        env = make(name)
        return gym.wrappers.TransformReward(env, lambda r: math.nan) if "torso_mass" in name else env

    monkeypatch.setattr(workers.evaluate, "make_env", nan_rewards_on_heavy_hoppers)
    display = Messages()
    assert run(db, settings, InProcessBackend(cpus=2), display) == "finished"

    recorded = rows(
        db,
        "SELECT t.name, v.status, v.mean_return, v.error FROM evaluations v "
        "JOIN target_envs t ON t.id = v.target_env_id",
    )
    assert len(recorded) == 8
    assert {(name, status) for name, status, _, _ in recorded} == {
        ("hopper", "ok"),
        ("hopper?torso_mass=6", "non_finite"),
    }
    for _, status, mean, error in recorded:
        assert (mean is None) == (status == "non_finite")
        assert status == "ok" or error == "1 of 1 episode returns are not finite (1 NaN, 0 infinite)"
    assert rows(db, "SELECT count(*) FROM episodes WHERE return IS NULL") == [(4,)]
    with db.session() as s:
        summary = experiment_summaries(s, "faults")[0]
    assert (summary.evaluations_done, summary.evaluations_non_finite, summary.evaluations_failed) == (8, 4, 0)
    assert sum("not finite" in line for line in display.lines) == 4

    # a resume finds nothing to do, and does not die on the NULLs
    assert run(db, settings, InProcessBackend(cpus=2)) == "finished"


class CorruptsItsFirstSnapshot(Trainer):
    """Run 1's trainer damages the object of its iteration-1 snapshot once it is written."""

    def run_iterations(self, n: int) -> Any:
        results = super().run_iterations(n)
        for result in results:
            for snap in result.snapshots:
                if self.config.seed == 0 and snap.iteration == 1:
                    corrupt(snap.uri)
        return results


def test_a_corrupt_snapshot_fails_only_its_own_evaluations(setup: tuple[Database, Settings]) -> None:
    db, settings = setup
    display = Messages()
    status = run(db, settings, InProcessBackend(cpus=2, trainer_factory=CorruptsItsFirstSnapshot), display)

    assert status == "failed"  # something could not be done, and the experiment says so
    (bad_id, bad_run, bad_sha), *_ = rows(
        db,
        "SELECT s.id, s.run_id, s.sha256 FROM snapshots s JOIN runs r ON r.id = s.run_id "
        "WHERE r.seed = 0 AND s.iteration = 1",
    )
    by_status = rows(db, "SELECT snapshot_id, status, error, episodes FROM evaluations ORDER BY snapshot_id")
    assert len(by_status) == 8, "the 7 healthy (snapshot, target) pairs of the batch are all evaluated"
    failed = [r for r in by_status if r[1] == "failed"]
    assert [r[0] for r in failed] == [bad_id, bad_id]
    for _, _, error, episodes in failed:
        assert f"snapshot {bad_id} (sha256 {bad_sha})" in error and "corrupt" in error
        assert f"`orch resume faults --run {bad_run}`" in error
        assert episodes == 0
    healthy = [r for r in by_status if r[0] != bad_id]
    assert len(healthy) == 6 and all(status == "ok" and episodes >= 1 for _, status, _, episodes in healthy)
    with db.session() as s:
        assert experiment_summaries(s, "faults")[0].evaluations_failed == 2
    assert any(f"snapshot {bad_id}" in line and "corrupt" in line for line in display.lines)

    # `orch resume --run` trains the run again from before the corrupt snapshot
    retrain = retrain_run(db, "faults", bad_run, SnapshotStore(settings.store_url).verify)
    assert retrain.from_iteration == 0 and len(retrain.dropped) == 1
    assert run(db, settings, InProcessBackend(cpus=2)) == "finished"
    assert rows(db, "SELECT status, count(*) FROM evaluations GROUP BY status") == [("ok", 8)]


def test_a_run_whose_last_snapshot_is_corrupt_resumes_from_the_newest_that_verifies(workdir: Path) -> None:
    db, settings = grid(workdir, steps=192)  # 3 iterations
    assert run(db, settings, InProcessBackend(cpus=2)) == "finished"
    (run_id, uri, sha), *_ = rows(
        db,
        "SELECT s.run_id, s.uri, s.sha256 FROM snapshots s JOIN runs r ON r.id = s.run_id "
        "WHERE r.seed = 0 AND s.iteration = 3",
    )
    corrupt(uri)
    with db.session() as s:  # the scheduler died while this run was training
        s.execute(text("UPDATE runs SET status = 'running' WHERE id = :i"), {"i": run_id})

    backend = InProcessBackend(cpus=2)
    display = Messages()
    assert run(db, settings, backend, display) == "finished"

    assert len(backend.trainers) == 1, "one start, no retries on the corrupt object"
    (attempts, error, iterations), *_ = rows(
        db, f"SELECT attempts, error, iterations_done FROM runs WHERE id = {run_id}"
    )
    assert attempts == 2 and iterations == 3
    assert error.startswith("resumed from iteration 2: 1 later snapshots do not verify")
    assert f"sha256 {sha[:12]}" in error and "corrupt" in error
    assert any(f"run {run_id}: resuming from iteration 2" in line for line in display.lines)
    (new_uri,), *_ = rows(db, f"SELECT uri FROM snapshots WHERE run_id = {run_id} AND iteration = 3")
    assert SnapshotStore(settings.store_url).verify(new_uri) is None
    assert rows(db, "SELECT status, count(*) FROM evaluations GROUP BY status") == [("ok", 12)]
    with db.session() as s:
        details = experiment_summaries(s, "faults", with_runs=True)[0].to_dict()["run_details"]
    assert any((r["error"] or "").startswith("resumed from iteration 2") for r in details)


class DivergesOnSeedOne(Trainer):
    """Seed 1's policy blows up before its first update, as a diverging run's would."""

    def __init__(self, config: TrainConfig, store_url: str, resume_uri: str | None) -> None:
        super().__init__(config, store_url, resume_uri)
        if config.seed == 1:
            with torch.no_grad():
                self.algorithm.policy.mean_net[0].weight.fill_(math.nan)  # type: ignore[attr-defined]


def test_a_diverging_run_fails_at_once_and_the_rest_of_the_grid_goes_on(
    setup: tuple[Database, Settings],
) -> None:
    db, settings = setup
    backend = InProcessBackend(cpus=2, trainer_factory=DivergesOnSeedOne)
    display = Messages()
    assert run(db, settings, backend, display) == "failed"

    runs = {seed: (status, attempts, error) for seed, status, attempts, error in rows(
        db, "SELECT seed, status, attempts, error FROM runs"
    )}  # fmt: skip
    assert runs[0] == ("finished", 1, None)
    status, attempts, error = runs[1]
    assert (status, attempts) == ("failed", 1), "not retried"
    assert error.startswith("NonFiniteError: training diverged at iteration 1: the protagonist's")
    assert len(backend.trainers) == 2
    assert rows(db, "SELECT count(*) FROM evaluations") == [(4,)], "seed 0's snapshots are all evaluated"
    assert any("not retried" in line for line in display.lines)
    assert rows(db, "SELECT count(*) FROM snapshots") == [(2,)], "no snapshot of the diverged run"


class VanishingBackend(InProcessBackend):
    """A backend that goes away once its first iteration is done: afterwards nothing completes (as
    `ray.wait` only times out once Ray is stopped under its driver) and the liveness check fails."""

    def __init__(self) -> None:
        super().__init__()
        self.gone = False
        self.checks = 0

    def wait(self, futures, timeout):  # type: ignore[no-untyped-def]
        if self.gone:
            return []
        ready = super().wait(futures, timeout)
        self.gone = True
        return ready

    def alive(self) -> bool:
        self.checks += 1
        return not self.gone


def test_a_backend_that_dies_stops_the_scheduler_as_interrupted(setup: tuple[Database, Settings]) -> None:
    from orchestrator.scheduler.backend import BackendDeadError

    db, settings = setup
    backend = VanishingBackend()
    display = Messages()
    scheduler = Scheduler(db, settings, "faults", display=display, backend=backend)
    scheduler.liveness.dead_after_s = 0.1  # two failed checks, a heartbeat apart
    with pytest.raises(BackendDeadError, match="has not answered"):
        scheduler.run()
    assert backend.checks >= 2
    assert {s for (s,) in rows(db, "SELECT status FROM runs")} == {"pending"}, "runs go back to pending"
    with db.session() as s:
        summary = experiment_summaries(s, "faults")[0]
    assert summary.scheduler is not None and not summary.scheduler.alive
    assert summary.effective_status == "interrupted"
    assert any("orch resume faults" in line for line in display.lines)

    assert run(db, settings, InProcessBackend()) == "finished"  # a resume loses nothing
    assert rows(db, "SELECT count(*), count(DISTINCT run_id || '-' || iteration) FROM snapshots") == [(4, 4)]
    assert rows(db, "SELECT count(*) FROM evaluations") == [(8,)]
