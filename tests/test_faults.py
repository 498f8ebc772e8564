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


def test_a_diverged_policy_is_recorded_and_the_experiment_finishes(workdir: Path) -> None:
    """Through the CLI and Ray: a run whose last snapshot is a diverged policy (NaN weights, as an
    extreme target such as gravity_scale=1e308 also gives) has its evaluations recorded as
    non-finite; the experiment finishes, `orch status` shows them, and a resume does not die."""
    import torch

    from db.models import Role, Snapshot
    from db.store import SnapshotStore
    from orchestrator.experiments import record_grid
    from orchestrator.grid.spec import load_grid
    from workers.algos.networks import GaussianPolicy
    from workers.algos.normalizer import RunningMeanStd
    from workers.snapshot import policy_state, write_snapshot

    path = workdir / "nan.yaml"
    path.write_text(GRID.format(name="nan", steps=256, targets="[hopper, {env: hopper, torso_mass: 6}]"))
    db = Database(os.environ["ORCH_DB_URL"])
    store = SnapshotStore(os.environ["ORCH_STORE_URL"])
    diverged = GaussianPolicy(11, 3)
    with torch.no_grad():
        diverged.mean_net[-1].bias.fill_(float("nan"))
    try:
        record_grid(db, load_grid(path))
        with db.session() as s:  # trained already: a sound snapshot, then the diverged last one
            for iteration, policy in ((1, GaussianPolicy(11, 3)), (2, diverged)):
                stored = write_snapshot(store, *policy_state(policy, RunningMeanStd(11)))
                s.add(
                    Snapshot(
                        run_id=1, role=Role.PROTAGONIST, iteration=iteration, timesteps=128 * iteration,
                        uri=stored.uri, sha256=stored.sha256, bytes=stored.bytes,
                    )
                )  # fmt: skip
    finally:
        db.dispose()

    result = CliRunner().invoke(app, ["resume", "nan", "--wait"])
    assert result.exit_code == 0, result.output

    data = status("nan")
    assert data["status"] == "finished"
    assert data["evaluations_done"] == data["evaluations_expected"] == 4
    assert data["evaluations_non_finite"] == 2 and data["evaluations_failed"] == 0
    table = CliRunner().invoke(app, ["status", "nan"], env={"COLUMNS": "250"})
    assert "4/4 (2 non-finite)" in table.stdout
    recorded = rows(
        "SELECT s.iteration, v.status, v.mean_return, v.error FROM evaluations v "
        "JOIN snapshots s ON s.id = v.snapshot_id ORDER BY s.iteration, v.id"
    )
    assert [(it, st) for it, st, _, _ in recorded] == [
        (1, "ok"),
        (1, "ok"),
        (2, "non_finite"),
        (2, "non_finite"),
    ]
    assert all(mean is None and "not finite" in error for _, st, mean, error in recorded if st != "ok")
    assert rows("SELECT count(*) FROM episodes WHERE return IS NULL")[0][0] >= 4
    report = CliRunner().invoke(app, ["report", "nan", "-o", str(workdir / "r.html")])
    assert report.exit_code == 0, report.output
    assert "Left out: 2 evaluations with a NaN or infinite return" in (workdir / "r.html").read_text()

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
    from orchestrator.grid.spec import load_grid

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
