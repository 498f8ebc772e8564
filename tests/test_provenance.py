"""Every experiment records what submitted it, and `orch status EXP` shows it."""

from __future__ import annotations

import json
import platform
import socket
import subprocess
from importlib import metadata
from pathlib import Path

from typer.testing import CliRunner

from db.models import Experiment
from db.session import Database
from orchestrator import provenance
from orchestrator.cli import app
from orchestrator.experiments import record_grid
from orchestrator.grid.spec import load_grid
from orchestrator.settings import Settings

GRID = """
name: prov
source: hopper
train:
  algorithm: ppo
  seed: 0
  num_envs: 2
  horizon: 64
  total_timesteps: 512
evaluate:
  episodes: 1
  steps_per_seed: 10
  targets: [hopper]
"""


def test_an_experiment_records_its_provenance_and_status_shows_it(workdir: Path) -> None:
    (workdir / "grid.yaml").write_text(GRID)
    db = Database(Settings.resolve().db_url)
    record_grid(db, load_grid(workdir / "grid.yaml"))
    with db.session() as s:
        recorded = json.loads(s.query(Experiment).one().provenance_json)
    db.dispose()

    repo = Path(provenance.__file__).resolve().parent
    head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True)
    assert recorded["commit"].removesuffix("-dirty") == head.stdout.strip()
    assert recorded["python"] == platform.python_version()
    assert recorded["torch"] == metadata.version("torch") and recorded["ray"] == metadata.version("ray")
    assert recorded["mujoco"] == metadata.version("mujoco")
    assert recorded["orch"] == metadata.version("orch")
    assert recorded["host"] == socket.gethostname()

    result = CliRunner().invoke(app, ["status", "prov"])
    assert result.exit_code == 0, result.output
    flat = " ".join(result.stdout.split())  # the line wraps at the terminal's width
    line = flat[flat.index("submitted with") :]
    assert line.startswith(f"submitted with orch {recorded['orch']} (commit {head.stdout.strip()[:12]}")
    assert f"torch {recorded['torch']}" in line and f"on {socket.gethostname()}" in line
    as_json = CliRunner().invoke(app, ["status", "prov", "--json"])
    assert json.loads(as_json.stdout)["provenance"] == recorded


def test_outside_a_checkout_there_is_no_commit(tmp_path: Path) -> None:
    assert provenance.git_commit(tmp_path) is None
    assert provenance.one_line({}) == "provenance not recorded"
