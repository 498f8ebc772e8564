"""The RARL family through the CLI and local Ray: both roles snapshotted, protagonists evaluated."""

from __future__ import annotations

import json
import os
from pathlib import Path

from sqlalchemy import text
from typer.testing import CliRunner

from db.session import Database
from orchestrator.cli import app

GRID = """
name: rarl-tiny
source: hopper
train:
  algorithm: [rarl, sc-rarl, acc-rarl]
  curriculum: ps                # the curriculum reads its adversaries back from the store
  chi: 0.5
  adversary_entropy_coef: 0.001
  seed: 0
  num_envs: 2
  horizon: 64
  batch_size: 32
  epochs: 2
  total_timesteps: 512          # 2 iterations of (2 x 64 protagonist + 2 x 64 adversary) steps
  snapshot_every: 1
evaluate:
  episodes: 2
  steps_per_seed: 60
  targets:
    - hopper
    - {env: hopper, torso_mass: 6}
"""


def test_rarl_grid_trains_both_roles_and_evaluates_protagonists(workdir: Path) -> None:
    grid = workdir / "rarl.yaml"
    grid.write_text(GRID)
    runner = CliRunner()
    result = runner.invoke(app, ["submit", str(grid), "--wait"])
    assert result.exit_code == 0, result.output

    status = json.loads(runner.invoke(app, ["status", "rarl-tiny", "--json"]).output)
    assert status["status"] == "finished"
    assert status["runs_by_status"] == {"finished": 3}
    assert status["evaluations_done"] == status["evaluations_expected"] == 3 * 2 * 2

    db = Database(os.environ["ORCH_DB_URL"], create=False)
    try:
        with db.session() as s:
            runs = s.execute(text("SELECT algorithm, timesteps_done FROM runs ORDER BY algorithm")).all()
            phases = s.execute(
                text(
                    "SELECT r.algorithm, m.iteration, m.phase, m.timesteps, m.value_loss "
                    "FROM train_metrics m JOIN runs r ON r.id = m.run_id "
                    "ORDER BY r.algorithm, m.iteration, m.timesteps"
                )
            ).all()
            snapshots = s.execute(
                text(
                    "SELECT role, count(*), count(DISTINCT run_id) FROM snapshots GROUP BY role ORDER BY role"
                )
            ).all()
            evaluated_roles = s.execute(
                text("SELECT DISTINCT s.role FROM evaluations e JOIN snapshots s ON s.id = e.snapshot_id")
            ).all()
    finally:
        db.dispose()

    assert runs == [("acc-rarl", 512), ("rarl", 512), ("sc-rarl", 512)]
    for algorithm in ("acc-rarl", "rarl", "sc-rarl"):
        rows = [row[1:] for row in phases if row[0] == algorithm]
        assert [row[:3] for row in rows] == [
            (1, "protagonist", 128),
            (1, "adversary", 256),
            (2, "protagonist", 384),
            (2, "adversary", 512),
        ]
        adversary_value_losses = [row[3] for row in rows if row[1] == "adversary"]
        # SC-RARL trains no critic in the adversary phase
        assert all((v is None) == (algorithm == "sc-rarl") for v in adversary_value_losses)
    assert [tuple(row) for row in snapshots] == [("adversary", 6, 3), ("protagonist", 6, 3)]
    assert [role for (role,) in evaluated_roles] == ["protagonist"]

    rows = json.loads(runner.invoke(app, ["sql", "SELECT * FROM buffer_results", "--json"]).output)
    assert len(rows) == 12 and {r["role"] for r in rows} == {"protagonist"}
    assert {r["algorithm"] for r in rows} == {"rarl", "sc-rarl", "acc-rarl"}
