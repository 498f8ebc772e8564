from __future__ import annotations

import pytest
from sqlalchemy import text

from db.errors import DuplicateError
from db.models import (
    Episode,
    Evaluation,
    Experiment,
    Role,
    Run,
    Snapshot,
    TargetEnv,
)
from db.session import Database


@pytest.fixture
def db(any_db_url: str) -> Database:
    """This suite runs on SQLite and on PostgreSQL."""
    database = Database(any_db_url)
    yield database
    database.dispose()


def _experiment_with_snapshot(db: Database) -> tuple[int, int, int]:
    with db.session() as s:
        exp = Experiment(name="e", spec_yaml="name: e", source="hopper", evaluate_json="{}")
        s.add(exp)
        s.flush()
        run = Run(
            experiment_id=exp.id,
            key="k1",
            algorithm="ppo",
            clip=0.2,
            seed=0,
            config_json="{}",
            total_iterations=3,
            total_timesteps=300,
        )
        target = TargetEnv(name="hopper", base="hopper", params_json="{}")
        s.add_all([run, target])
        s.flush()
        snap = Snapshot(
            run_id=run.id,
            role=Role.PROTAGONIST,
            iteration=1,
            timesteps=100,
            train_return=1.0,
            uri="file:///x",
            sha256="0" * 64,
            bytes=1,
        )
        s.add(snap)
        s.flush()
        return run.id, snap.id, target.id


def test_sqlite_uses_wal_and_a_busy_timeout(db: Database) -> None:
    if db.engine.dialect.name != "sqlite":
        pytest.skip("SQLite settings")
    with db.session() as s:
        assert s.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert s.execute(text("PRAGMA busy_timeout")).scalar() >= 1000
        assert s.execute(text("PRAGMA foreign_keys")).scalar() == 1


def test_duplicate_snapshot_is_refused(db: Database) -> None:
    run_id, _, _ = _experiment_with_snapshot(db)
    with pytest.raises(DuplicateError), db.session() as s:
        s.add(
            Snapshot(
                run_id=run_id,
                role=Role.PROTAGONIST,
                iteration=1,
                timesteps=100,
                uri="file:///y",
                sha256="1" * 64,
                bytes=1,
            )
        )
    with db.session() as s:  # the same iteration for the other role is a different snapshot
        s.add(
            Snapshot(
                run_id=run_id,
                role=Role.ADVERSARY,
                iteration=1,
                timesteps=100,
                uri="file:///z",
                sha256="2" * 64,
                bytes=1,
            )
        )


def test_duplicate_evaluation_is_refused_and_rolls_back(db: Database) -> None:
    _, snap_id, target_id = _experiment_with_snapshot(db)
    with db.session() as s:
        s.add(
            Evaluation(
                snapshot_id=snap_id,
                target_env_id=target_id,
                episodes=1,
                mean_return=1.0,
                std_return=0.0,
                mean_length=10.0,
            )
        )
    with pytest.raises(DuplicateError), db.session() as s:
        s.add(TargetEnv(name="hopper?torso_mass=6", base="hopper", params_json="{}"))
        s.flush()
        s.add(
            Evaluation(
                snapshot_id=snap_id,
                target_env_id=target_id,
                episodes=1,
                mean_return=2.0,
                std_return=0.0,
                mean_length=10.0,
            )
        )
    with db.session() as s:  # the whole failed transaction is gone, the first evaluation stays
        assert s.execute(text("SELECT count(*) FROM target_envs")).scalar() == 1
        assert s.execute(text("SELECT mean_return FROM evaluations")).scalar() == 1.0


def test_duplicate_episode_and_experiment_names_are_refused(db: Database) -> None:
    _, snap_id, target_id = _experiment_with_snapshot(db)
    with db.session() as s:
        ev = Evaluation(
            snapshot_id=snap_id,
            target_env_id=target_id,
            episodes=1,
            mean_return=1.0,
            std_return=0.0,
            mean_length=10.0,
        )
        s.add(ev)
        s.flush()
        s.add(Episode(evaluation_id=ev.id, seed=0, episode=0, return_=1.0, length=10))
    with pytest.raises(DuplicateError), db.session() as s:
        s.add(Episode(evaluation_id=ev.id, seed=0, episode=0, return_=2.0, length=10))
    with pytest.raises(DuplicateError), db.session() as s:
        s.add(Experiment(name="e", spec_yaml="", source="hopper", evaluate_json="{}"))


def test_buffer_results_view_joins_everything(db: Database) -> None:
    _, snap_id, target_id = _experiment_with_snapshot(db)
    with db.session() as s:
        s.add(
            Evaluation(
                snapshot_id=snap_id,
                target_env_id=target_id,
                episodes=4,
                mean_return=12.5,
                std_return=1.5,
                mean_length=10.0,
            )
        )
    with db.session() as s:
        row = s.execute(text("SELECT * FROM buffer_results")).mappings().one()
    expected = {
        "experiment": "e",
        "algorithm": "ppo",
        "clip": 0.2,
        "seed": 0,
        "role": "protagonist",
        "iteration": 1,
        "timesteps": 100,
        "target": "hopper",
        "episodes": 4,
        "mean_return": 12.5,
        "std_return": 1.5,
    }
    assert {k: row[k] for k in expected} == expected


def test_schema_creation_is_idempotent(any_db_url: str) -> None:
    url = any_db_url
    Database(url).dispose()
    Database(url).dispose()
