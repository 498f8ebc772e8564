"""`orch tune` through the command line and local Ray: detached, killed with -9, resumed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from sqlalchemy import text

from db.session import Database

TUNE = """
name: e2e-study
source: hopper
train: {algorithm: ppo, seed: 0, num_envs: 2, horizon: 32, batch_size: 32, epochs: 1, total_timesteps: 256,
        snapshot_every: 2}
search:
  clip: [0.1, 0.2, 0.3]
validation: [{env: hopper, torso_mass: 5}]
targets: [{env: hopper, torso_mass: 7}]
objective: {metric: best_snapshot, episodes: 1, steps_per_seed: 20}
evaluate: {episodes: 2, steps_per_seed: 20}
n_trials: 3
parallel: 1
sampler: {type: random, seed: 1}
pruner: none
"""


def orch(*args: str) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", *args], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def status() -> dict:
    return json.loads(orch("status", "e2e-study", "--json").stdout)


def wait_for(predicate, timeout: float = 300.0):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(1.0)
    raise AssertionError("timed out")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.slow
def test_a_killed_study_resumes_without_a_duplicate_trial(workdir: Path) -> None:
    (workdir / "t.yaml").write_text(TUNE)
    out = orch("tune", "t.yaml")
    assert "scheduler started in the background" in out.stdout
    first = wait_for(lambda: (s := status())["study"]["complete"] >= 1 and s["study"]["running"] >= 1 and s)
    pid = first["scheduler"]["pid"]
    os.kill(pid, signal.SIGKILL)  # the scheduler dies mid-study
    wait_for(lambda: not alive(pid))
    assert status()["status"] == "interrupted"
    orch("resume", "e2e-study", "--wait")

    final = status()
    assert final["study"]["finished"] is True and final["study"]["complete"] == 3
    study = optuna.load_study(study_name="e2e-study", storage=os.environ["ORCH_DB_URL"])
    assert [t.number for t in study.trials] == [0, 1, 2]
    assert all(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials)
    assert all(sorted(t.intermediate_values) == [2, 4] for t in study.trials)
    with Database(os.environ["ORCH_DB_URL"]).session() as s:
        mapped = s.execute(text("SELECT trial_number, run_id FROM tuning_trials ORDER BY trial_number")).all()
        runs = s.execute(text("SELECT count(*), count(DISTINCT key) FROM runs")).one()
    assert [n for n, _ in mapped] == [0, 1, 2]
    distinct = len({json.dumps(t.params, sort_keys=True) for t in study.trials})
    assert tuple(runs) == (distinct, distinct)  # no run trained twice, none lost
