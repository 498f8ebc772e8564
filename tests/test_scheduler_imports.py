"""The scheduler's process never imports torch, MuJoCo or Gymnasium: it builds the actors' Ray
wrappers from `workers.host`, passes configs on and records results (`workers.jobs`), while the worker
processes import what they run. Checked in a fresh interpreter that submits a grid and runs it on
local Ray, as `orch submit --wait` does."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

GRID = """
name: light
source: hopper
train:
  algorithm: ppo
  seed: [0]
  num_envs: 2
  horizon: 32
  batch_size: 32
  epochs: 1
  total_timesteps: 128
  snapshot_every: 1
evaluate:
  episodes: 1
  steps_per_seed: 10
  targets: [hopper, {env: hopper, torso_mass: 6}]
"""

SCRIPT = """
import json, logging, sys
import ray
from factories import Quiet
from db.session import Database
from orchestrator.experiments import record_grid
from orchestrator.grid.spec import load_grid
from orchestrator.scheduler import Scheduler
from orchestrator.settings import Settings

settings = Settings.resolve()
db = Database(settings.db_url)
record_grid(db, load_grid("grid.yaml"))
ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
status = Scheduler(db, settings, "light", display=Quiet()).run()
ray.shutdown()
with db.session() as s:
    from sqlalchemy import text
    evaluations = s.execute(text("SELECT count(*) FROM evaluations")).scalar_one()
heavy = sorted(m for m in ("torch", "mujoco", "gymnasium", "safetensors") if m in sys.modules)
print(json.dumps({"status": status, "evaluations": evaluations, "heavy": heavy}))
"""


def test_the_scheduler_process_imports_no_torch(workdir: Path) -> None:
    (workdir / "grid.yaml").write_text(GRID)
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [sys.executable, "-c", SCRIPT],
        cwd=workdir,
        env={**os.environ, "PYTHONPATH": os.pathsep.join([str(root), str(root / "tests")])},
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["status"] == "finished"
    assert result["evaluations"] == 4  # two snapshots on two targets: the jobs did run
    assert result["heavy"] == [], "the scheduler's process imported what only the workers need"
