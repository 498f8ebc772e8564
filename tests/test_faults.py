"""Faults in results: NaN and infinite returns, corrupt snapshots, diverging training.

Each is recorded with its reason and the experiment goes on; none crashes or blocks the scheduler.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from sqlalchemy import text
from typer.testing import CliRunner

from db.session import Database
from orchestrator.cli import app

GRID = """
name: {name}
source: hopper
train:
  algorithm: ppo
  seed: 0
  num_envs: 2
  horizon: 64
  batch_size: 32
  epochs: 1
  total_timesteps: {steps}
  snapshot_every: 1
evaluate:
  episodes: 2
  steps_per_seed: 20
  targets: {targets}
"""


def submit(workdir: Path, name: str, *, steps: int = 256, targets: str = "[hopper]") -> CliRunner:
    path = workdir / f"{name}.yaml"
    path.write_text(GRID.format(name=name, steps=steps, targets=targets))
    return CliRunner().invoke(app, ["submit", str(path), "--wait"])


def status(name: str) -> dict:
    result = CliRunner().invoke(app, ["status", name, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def rows(query: str) -> list[tuple]:
    db = Database(os.environ["ORCH_DB_URL"], create=False)
    try:
        with db.session() as s:
            return [tuple(r) for r in s.execute(text(query)).all()]
    finally:
        db.dispose()


def test_a_non_finite_target_is_recorded_and_the_experiment_finishes(workdir: Path) -> None:
    result = submit(workdir, "nan", targets="[hopper, 'hopper?gravity_scale=1e308']")
    assert result.exit_code == 0, result.output

    data = status("nan")
    assert data["status"] == "finished"
    assert data["evaluations_done"] == data["evaluations_expected"] == 4
    assert data["evaluations_non_finite"] == 2 and data["evaluations_failed"] == 0
    table = CliRunner().invoke(app, ["status", "nan"], env={"COLUMNS": "250"})
    assert "4/4 (2 non-finite)" in table.stdout
    recorded = rows(
        "SELECT t.name, v.status, v.mean_return, v.error FROM evaluations v "
        "JOIN target_envs t ON t.id = v.target_env_id ORDER BY t.name, v.id"
    )
    assert [(name, st) for name, st, _, _ in recorded] == [
        ("hopper", "ok"), ("hopper", "ok"), ("hopper?gravity_scale=1e308", "non_finite"),
        ("hopper?gravity_scale=1e308", "non_finite"),
    ]  # fmt: skip
    assert all(mean is None and "not finite" in error for _, st, mean, error in recorded if st != "ok")
    assert rows("SELECT count(*) FROM episodes WHERE return IS NULL")[0][0] >= 4

    again = CliRunner().invoke(app, ["resume", "nan", "--wait"])
    assert again.exit_code == 0, again.output
    assert "nothing left to do" in again.output


def test_the_corrupt_snapshot_hint_names_a_command_that_exists() -> None:
    from db.store import CorruptObjectError
    from orchestrator.errors import describe_error

    shown = describe_error(CorruptObjectError("snapshot file:///x is corrupt"))
    assert shown is not None and shown.hint is not None
    assert "`orch resume EXPERIMENT --run RUN`" in shown.hint
    help_text = CliRunner().invoke(app, ["resume", "--help"], env={"COLUMNS": "200"}).stdout
    assert "--run" in help_text


def test_resume_run_refuses_a_run_of_another_experiment(workdir: Path) -> None:
    path = workdir / "one.yaml"
    path.write_text(GRID.format(name="one", steps=128, targets="[hopper]"))
    from orchestrator.experiments import record_grid
    from orchestrator.spec import load_grid

    db = Database(os.environ["ORCH_DB_URL"])
    try:
        record_grid(db, load_grid(path))
    finally:
        db.dispose()
    result = CliRunner().invoke(app, ["resume", "one", "--run", "99"])
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        "error: experiment one has no run 99",
        "hint: `orch status one` lists its runs",
    ]
