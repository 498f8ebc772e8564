from __future__ import annotations

from pathlib import Path

import pytest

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
