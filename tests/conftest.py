from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from services import S3_ENV, PostgresServer, S3Server, postgres_server, s3_server

import orchestrator.grid.calibration as calibration
from db.session import Database
from db.store import SnapshotStore


@pytest.fixture
def workdir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A fresh working directory with the embedded defaults pointing inside it."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("ORCH_DB_URL", f"sqlite:///{tmp_path / 'orch.db'}")
    monkeypatch.setenv("ORCH_STORE_URL", f"file://{tmp_path / 'orch-store'}")
    monkeypatch.setenv("ORCH_LOG_DIR", str(tmp_path / "orch-logs"))
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    return tmp_path


@pytest.fixture
def db(tmp_path: Path) -> Database:
    database = Database(f"sqlite:///{tmp_path / 'test.db'}")
    yield database
    database.dispose()


@pytest.fixture
def store(tmp_path: Path) -> SnapshotStore:
    return SnapshotStore(f"file://{tmp_path / 'store'}")


@pytest.fixture(scope="session")
def postgres() -> Iterator[PostgresServer]:
    """A real PostgreSQL server for the whole test session (skipped outside CI if not installed)."""
    with postgres_server() as server:
        yield server


@pytest.fixture(params=["sqlite", "postgresql"])
def any_db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """The URL of a new empty database, once on SQLite and once on PostgreSQL."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'test.db'}"
    return request.getfixturevalue("postgres").new_database()


@pytest.fixture(scope="session")
def s3() -> Iterator[S3Server]:
    """moto's S3 server for the whole test session, with the AWS variables pointing at it."""
    with s3_server() as server:
        saved = {k: os.environ.get(k) for k in S3_ENV}
        os.environ.update(S3_ENV)
        try:
            yield server
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


# --- the dry run's calibration -----------------------------------------------------------------------

REAL_MEASUREMENTS = {
    name: getattr(calibration, name)
    for name in ("measure_training", "measure_evaluation", "measure_startup", "measure_parallel")
}
"""the calibration's real timing functions (a test puts them back with `real_measurements`)"""
STAND_IN_TRAIN_STEPS_PER_S = 20_000.0
STAND_IN_EVAL_STEPS_PER_S = 30_000.0
STAND_IN_STARTUP_S = 2.0


@pytest.fixture(autouse=True)
def _calibration_stand_ins(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """No test times this machine for a dry run (seconds of CPU a layout) or reads or writes the
    user's calibration cache: each test has a cache file of its own, and the timing functions are
    stand-ins with fixed rates (and an ideal machine's parallel speed-up)."""
    monkeypatch.setenv(calibration.CACHE_ENV, str(tmp_path_factory.mktemp("calibration") / "cache.json"))
    monkeypatch.setattr(
        calibration, "measure_training", lambda config, train_cpus: ([STAND_IN_TRAIN_STEPS_PER_S], 0.1)
    )
    monkeypatch.setattr(
        calibration,
        "measure_evaluation",
        lambda env, episodes, snapshots: ([STAND_IN_EVAL_STEPS_PER_S], 0.01),
    )
    monkeypatch.setattr(calibration, "measure_startup", lambda ray_address=None: STAND_IN_STARTUP_S)
    monkeypatch.setattr(
        calibration, "measure_parallel", lambda env, processes, seconds=0.0, rounds=1: float(processes)
    )


@pytest.fixture
def real_measurements(monkeypatch: pytest.MonkeyPatch) -> None:
    """The calibration's real timing functions, for a test of them."""
    for name, fn in REAL_MEASUREMENTS.items():
        monkeypatch.setattr(calibration, name, fn)
