"""Defects a hostile review found in select, the store and status (each test failed before its fix):
a corrupt snapshot no longer poisons an experiment and is scored again once repaired, select says what
it left out and when the buffer is partial, an unwritable store is refused before anything trains, a
failed write leaves no partial file, and an empty orch.db is named, not written into."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select, text
from typer.testing import CliRunner

from db.models import Experiment, Run, RunStatus, Snapshot
from db.objectfs import StoreError
from db.session import Database
from db.store import SnapshotStore
from orchestrator.cli import app
from orchestrator.experiments import record_grid
from orchestrator.grid.spec import EvaluateSpec, load_grid, parse_grid
from orchestrator.scheduler import Scheduler
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.select.jobs import Budgets, ensure_evaluations, left_out
from orchestrator.settings import Settings
from tests.factories import no_room_past
from tests.test_select_jobs import GRID, HEAVIER, HEAVY, VALIDATION, Quiet

BUDGETS = Budgets.of(EvaluateSpec(episodes=2, steps_per_seed=10).protocol, episodes=1)


def _trained(workdir: Path) -> tuple[Database, Settings]:
    settings = Settings.resolve()
    db = Database(settings.db_url)
    (workdir / "grid.yaml").write_text(GRID)
    record_grid(db, load_grid(workdir / "grid.yaml"))
    assert Scheduler(db, settings, "buf", display=Quiet(), backend=InProcessBackend()).run() == "finished"
    return db, settings


def _status(db: Database) -> str:
    with db.session() as s:
        return s.scalar(select(Experiment.status)).value


def _select(db: Database, settings: Settings, *extra: str) -> Any:
    args = ["select", "buf", "--validation", VALIDATION, "--targets", HEAVY, "--episodes", "1"]
    return CliRunner().invoke(app, [*args, *extra, "--db", db.url, "--store", settings.store_url])


def test_a_corrupt_snapshot_is_left_out_said_and_scored_again_once_repaired(workdir: Path) -> None:
    db, settings = _trained(workdir)
    with db.session() as s:
        sid, uri = s.execute(select(Snapshot.id, Snapshot.uri).order_by(Snapshot.iteration)).first()
    path = Path(uri.removeprefix("file://"))
    good = path.read_bytes()
    path.write_bytes(good[:-10] + b"corrupted!")

    ensure_evaluations(
        db, settings, "buf", (VALIDATION,), (HEAVY, HEAVIER), BUDGETS, quiet=True, backend=InProcessBackend()
    )
    assert _status(db) == "finished"  # select's evaluations do not fail the experiment
    outs = left_out(db, "buf", (VALIDATION,), (HEAVY, HEAVIER), BUDGETS)
    # the validation and the held-out evaluation the experiment had not made (its own, of HEAVY, stand)
    assert {(x.snapshot_id, x.target) for x in outs} == {(sid, VALIDATION), (sid, HEAVIER)}
    assert all("sha256" in x.reason for x in outs)

    path.write_bytes(good)  # repaired
    ensure_evaluations(
        db, settings, "buf", (VALIDATION,), (HEAVY, HEAVIER), BUDGETS, quiet=True, backend=InProcessBackend()
    )
    assert left_out(db, "buf", (VALIDATION,), (HEAVY, HEAVIER), BUDGETS) == []
    with db.session() as s:
        statuses = s.execute(
            text("SELECT status FROM validation_results WHERE snapshot_id = :s AND purpose = 'validation'"),
            {"s": sid},
        ).all()
    assert statuses == [("ok",)]
    assert _status(db) == "finished"
    db.dispose()


def test_select_lists_what_it_left_out(workdir: Path) -> None:
    db, settings = _trained(workdir)
    with db.session() as s:
        uri = s.scalar(select(Snapshot.uri).order_by(Snapshot.iteration.desc()))
    Path(uri.removeprefix("file://")).write_bytes(b"not a snapshot")
    ensure_evaluations(
        db, settings, "buf", (VALIDATION,), (HEAVY,), BUDGETS, quiet=True, backend=InProcessBackend()
    )
    result = _select(db, settings, "--json")
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert [x["target"] for x in doc["left_out"]] == [VALIDATION] and doc["partial"] is None
    plain = _select(db, settings)
    assert "left out: snapshot" in plain.stderr and VALIDATION in plain.stderr
    db.dispose()


def test_select_on_a_running_experiment_says_the_buffer_is_partial(workdir: Path) -> None:
    db, settings = _trained(workdir)
    ensure_evaluations(
        db, settings, "buf", (VALIDATION,), (HEAVY,), BUDGETS, quiet=True, backend=InProcessBackend()
    )
    with db.session() as s:
        s.execute(text("UPDATE runs SET status = 'running'"))
    result = _select(db, settings, "--json")
    assert result.exit_code == 0, result.output
    assert "still training (1 of 1 runs unfinished)" in result.stderr
    assert "still training" in json.loads(result.stdout)["partial"]
    db.dispose()


def test_select_on_an_experiment_without_snapshots_is_bad_input(workdir: Path) -> None:
    settings = Settings.resolve()
    db = Database(settings.db_url)
    (workdir / "grid.yaml").write_text(GRID)
    record_grid(db, load_grid(workdir / "grid.yaml"))
    result = _select(db, settings)
    assert result.exit_code == 2 and "no snapshots to choose from yet" in result.stderr
    db.dispose()


# --- the store ------------------------------------------------------------------------------------------


def test_a_failed_write_leaves_no_partial_file(tmp_path: Path) -> None:
    store = SnapshotStore(f"file://{tmp_path / 'store'}")
    store.put(b"small")  # the directories exist
    with no_room_past(1000), pytest.raises(StoreError, match="cannot write snapshot"):
        store.put(b"x" * 100_000)
    assert [p.name for p in (tmp_path / "store").rglob("*.tmp")] == []


def test_an_unwritable_store_is_refused_before_anything_is_recorded_or_trained(workdir: Path) -> None:
    (workdir / "blocked").write_text("a file where the store's directory would go")
    store_url = f"file://{workdir / 'blocked' / 'store'}"
    (workdir / "grid.yaml").write_text(GRID)
    result = CliRunner().invoke(app, ["submit", "grid.yaml", "--store", store_url])
    assert result.exit_code == 1 and "cannot write to the snapshot store" in result.stderr
    assert not (workdir / "orch.db").exists()  # nothing recorded

    settings = Settings.resolve(store_url=store_url)
    db = Database(settings.db_url)
    record_grid(db, parse_grid(GRID, "g.yaml"))
    assert Scheduler(db, settings, "buf", display=Quiet(), backend=InProcessBackend()).run() == "failed"
    with db.session() as s:
        run = s.scalar(select(Run))
        assert (run.status, run.attempts, run.iterations_done) == (RunStatus.PENDING, 0, 0)
    db.dispose()


def test_a_writable_store_passes_the_check_and_keeps_no_probe(tmp_path: Path) -> None:
    store = SnapshotStore(f"file://{tmp_path / 'store'}")
    store.check_writable()
    assert [p for p in (tmp_path / "store").rglob("*") if p.is_file()] == []


# --- status ---------------------------------------------------------------------------------------------


def test_an_empty_orch_db_is_named_and_left_empty(workdir: Path) -> None:
    (workdir / "orch.db").write_bytes(b"")
    result = CliRunner().invoke(app, ["status"])
    assert result.exit_code == 2 and "is an empty file, not an orch database" in result.stderr
    assert (workdir / "orch.db").stat().st_size == 0
    assert sorted(p.name for p in workdir.iterdir()) == ["orch.db"]


IMPORTS_AFTER = """
import sys
from typer.testing import CliRunner
from orchestrator.cli import app
result = CliRunner().invoke(app, sys.argv[1:])
print(result.exit_code, sorted(m for m in ("torch", "ray", "mujoco") if m in sys.modules))
"""


@pytest.mark.parametrize(
    "args",
    [
        ["resume", "buf"],
        ["select", "buf", "--validation", VALIDATION, "--targets", HEAVY, "--episodes", "1"],
        ["status", "buf"],
    ],
    ids=["resume", "select", "status"],
)
def test_a_command_with_nothing_to_do_starts_no_ray_and_loads_no_torch(
    args: list[str], workdir: Path
) -> None:
    """Their start-up is most of what such a command costs: torch, Ray and MuJoCo are seconds of it."""
    import subprocess
    import sys

    db, settings = _trained(workdir)
    ensure_evaluations(
        db, settings, "buf", (VALIDATION,), (HEAVY,), BUDGETS, quiet=True, backend=InProcessBackend()
    )
    db.dispose()
    done = subprocess.run(
        [sys.executable, "-c", IMPORTS_AFTER, *args], capture_output=True, text=True, check=True
    )
    assert done.stdout.split(maxsplit=1) == ["0", "[]\n"], done.stdout + done.stderr
