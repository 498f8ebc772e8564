"""The whole pipeline through the CLI and local Ray: submit, train, snapshot, evaluate, query, resume."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import text
from typer.testing import CliRunner

from db.session import Database
from orchestrator.cli import app

TINY = """
name: {name}
source: hopper
train:
  algorithm: ppo
  clip: [0.05, 0.2]
  seed: 0
  num_envs: 2
  horizon: 64
  batch_size: 32
  epochs: 2
  total_timesteps: {steps}
  snapshot_every: {snapshot_every}
evaluate:
  episodes: 2
  steps_per_seed: 60
  targets:
    - hopper
    - {{env: hopper, torso_mass: 6}}
"""

TABLES = ("experiments", "runs", "train_metrics", "snapshots", "target_envs", "evaluations", "episodes")


def counts(db_url: str) -> dict[str, int]:
    db = Database(db_url, create=False)
    try:
        with db.session() as s:
            return {t: s.execute(text(f"SELECT count(*) FROM {t}")).scalar_one() for t in TABLES}
    finally:
        db.dispose()


def write_grid(workdir: Path, name: str, steps: int, snapshot_every: int = 1) -> Path:
    path = workdir / f"{name}.yaml"
    path.write_text(TINY.format(name=name, steps=steps, snapshot_every=snapshot_every))
    return path


def test_submit_wait_trains_snapshots_evaluates_and_resubmit_adds_nothing(workdir: Path) -> None:
    runner = CliRunner()
    grid = write_grid(workdir, "tiny", steps=256)  # 2 iterations of 2 x 64 steps per run
    result = runner.invoke(app, ["submit", str(grid), "--wait"])
    assert result.exit_code == 0, result.output
    db_url = os.environ["ORCH_DB_URL"]

    n = counts(db_url)
    assert n["experiments"] == 1 and n["runs"] == 2
    assert n["train_metrics"] == 4  # 2 runs x 2 iterations
    assert n["snapshots"] == 4  # a snapshot every iteration
    assert n["target_envs"] == 2
    assert n["evaluations"] == 8  # 4 snapshots x 2 targets
    assert n["episodes"] >= 8 * 2  # every seed has at least one row

    status = runner.invoke(app, ["status", "tiny", "--json"])
    assert status.exit_code == 0, status.output
    data = json.loads(status.output)
    assert data["status"] == "finished"
    assert data["runs_by_status"] == {"finished": 2}
    assert data["evaluations_done"] == data["evaluations_expected"] == 8
    assert data["scheduler"]["alive"] is False

    sql = runner.invoke(app, ["sql", "SELECT * FROM buffer_results ORDER BY run_id, iteration", "--json"])
    assert sql.exit_code == 0, sql.output
    rows = json.loads(sql.output)
    assert len(rows) == 8
    assert {r["target"] for r in rows} == {"hopper", "hopper?torso_mass=6"}
    assert {r["iteration"] for r in rows} == {1, 2}
    assert all(r["episodes"] >= 2 and r["role"] == "protagonist" for r in rows)

    with Database(db_url, create=False).session() as s:
        per_eval = s.execute(
            text(
                'SELECT v.episodes, count(e.seed), avg(e."return"), v.mean_return FROM evaluations v '
                "JOIN episodes e ON e.evaluation_id = v.id GROUP BY v.id"
            )
        ).all()
    for episodes, rows_n, mean_of_rows, mean_return in per_eval:
        assert episodes == rows_n
        assert mean_of_rows == pytest.approx(mean_return)

    again = runner.invoke(app, ["submit", str(grid), "--wait"])
    assert again.exit_code == 0, again.output
    assert "nothing new" in again.output
    assert counts(db_url) == n

    # a snapshot whose bytes no longer match its sha256 is refused, and the experiment says so
    with Database(db_url, create=False).session() as s:
        first = text("SELECT id, uri, run_id FROM snapshots ORDER BY id LIMIT 1")
        snap_id, uri, run_id = s.execute(first).one()
        s.execute(
            text(
                "DELETE FROM episodes WHERE evaluation_id IN"
                " (SELECT id FROM evaluations WHERE snapshot_id = :i)"
            ),
            {"i": snap_id},
        )
        s.execute(text("DELETE FROM evaluations WHERE snapshot_id = :i"), {"i": snap_id})
    path = Path(uri.removeprefix("file://"))
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    resumed = runner.invoke(app, ["resume", "tiny", "--wait"])
    assert resumed.exit_code == 1, resumed.output
    assert "corrupt" in resumed.output
    status = json.loads(runner.invoke(app, ["status", "tiny", "--json"]).output)
    assert status["status"] == "failed"
    # the corrupt snapshot's evaluations are recorded as failed, naming it and how to train it again
    assert counts(db_url)["evaluations"] == n["evaluations"]
    assert status["evaluations_failed"] == 2
    with Database(db_url, create=False).session() as s:
        errors = s.execute(text("SELECT error FROM evaluations WHERE status = 'failed'")).scalars().all()
    assert len(errors) == 2
    assert all(f"snapshot {snap_id} " in e and "corrupt" in e for e in errors)
    assert all(f"orch resume tiny --run {run_id}" in e for e in errors)


def test_bad_grid_through_the_cli_exits_2_and_writes_nothing(workdir: Path) -> None:
    bad = workdir / "bad.yaml"
    bad.write_text(TINY.format(name="bad", steps=0, snapshot_every=1))
    result = CliRunner().invoke(app, ["submit", str(bad)])
    assert result.exit_code == 2
    assert "train.total_timesteps" in result.output and str(bad) in result.output
    assert not (workdir / "orch.db").exists()
    assert not (workdir / "orch-store").exists()


def test_dry_run_writes_nothing(workdir: Path) -> None:
    grid = write_grid(workdir, "dry", steps=256)
    result = CliRunner().invoke(app, ["submit", str(grid), "--dry-run", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert data["runs"] == 2
    assert data["train_timesteps"] == 2 * 256
    assert data["eval_timesteps"] == 4 * 2 * 2 * 60  # snapshots x targets x episodes x steps_per_seed
    assert data["core_hours"] > 0
    assert not (workdir / "orch.db").exists()


class KillFirstTrainer:
    """A display that SIGKILLs the first training worker after its first iteration: a crashed node."""

    def __init__(self) -> None:
        self.scheduler = None
        self.killed = False
        self.ended: dict[int, str] = {}

    def run_started(self, run_id, label, done, total):  # type: ignore[no-untyped-def]
        pass

    def run_progress(self, run_id, done):  # type: ignore[no-untyped-def]
        if self.killed or done < 1:
            return
        import ray

        job = next(j for j in self.scheduler.jobs.training.values() if j.run_id == run_id)  # type: ignore[union-attr]
        os.kill(ray.get(job.actor.pid.remote()), signal.SIGKILL)
        self.killed = True

    def run_ended(self, run_id, status):  # type: ignore[no-untyped-def]
        self.ended[run_id] = status

    def evaluations(self, done, total):  # type: ignore[no-untyped-def]
        pass

    def message(self, text):  # type: ignore[no-untyped-def]
        pass


def test_killed_training_worker_restarts_from_its_last_snapshot(workdir: Path) -> None:
    from orchestrator.experiments import record_grid
    from orchestrator.grid.spec import load_grid
    from orchestrator.scheduler import Scheduler
    from orchestrator.settings import Settings

    settings = Settings.resolve()
    db = Database(settings.db_url)
    grid = load_grid(write_grid(workdir, "crash", steps=512))  # 4 iterations per run
    record_grid(db, grid)
    display = KillFirstTrainer()
    scheduler = Scheduler(db, settings, "crash", display=display, max_training_jobs=1)
    display.scheduler = scheduler
    assert scheduler.run() == "finished"
    assert display.killed
    with db.session() as s:
        attempts = sorted(s.execute(text("SELECT attempts FROM runs")).scalars())
        per_run = s.execute(
            text("SELECT run_id, count(*), count(DISTINCT iteration) FROM snapshots GROUP BY run_id")
        ).all()
        metrics = s.execute(text("SELECT run_id, count(*) FROM train_metrics GROUP BY run_id")).all()
    assert attempts == [1, 2]
    assert all(n == distinct == 4 for _, n, distinct in per_run)
    assert all(n == 4 for _, n in metrics)
    assert counts(settings.db_url)["evaluations"] == 2 * 4 * 2


def _orch(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", *args], capture_output=True, text=True, timeout=300
    )
    if check:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def _status(name: str) -> dict:
    return json.loads(_orch("status", name, "--json").stdout)


def _wait_for(predicate, timeout: float = 180.0):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError("timed out")


def test_detached_scheduler_survives_its_terminal_and_resume_after_a_crash(workdir: Path) -> None:
    # 128 iterations per run, a snapshot every 8th: training lasts long enough after the resume for
    # evaluations to land while it goes on, even when a loaded machine is slow to start Ray workers
    grid = write_grid(workdir, "detached", steps=16_384, snapshot_every=8)
    out = _orch("submit", str(grid), "--train-cpus", "2")
    assert "log:" in out.stdout
    first = _wait_for(lambda: (s := _status("detached"))["snapshots"] >= 2 and s)
    assert first["scheduler"]["alive"] is True
    assert Path(first["scheduler"]["log_path"]).exists()

    os.kill(first["scheduler"]["pid"], signal.SIGKILL)  # the scheduler crashes mid-experiment
    _wait_for(lambda: not _pid_alive(first["scheduler"]["pid"]))
    resumed = _orch("resume", "detached", "--wait")
    # the runs still training when it died, or (if both had ended) the evaluations it had left
    left = re.search(r"\b(\d+) runs? to continue, (\d+) evaluations? to do", resumed.stdout)
    assert left is not None and int(left[1]) + int(left[2]) > 0, resumed.stdout
    final = _status("detached")
    assert final["status"] == "finished"
    assert final["runs_by_status"] == {"finished": 2}
    assert final["snapshots"] == 32
    assert final["evaluations_done"] == final["evaluations_expected"] == 64
    n = counts(os.environ["ORCH_DB_URL"])
    assert n["snapshots"] == 32 and n["evaluations"] == 64 and n["train_metrics"] == 256
    with Database(os.environ["ORCH_DB_URL"], create=False).session() as s:
        first_eval, last_snapshot = s.execute(
            text("SELECT (SELECT min(created_at) FROM evaluations), (SELECT max(created_at) FROM snapshots)")
        ).one()
    # snapshots are evaluated while training goes on
    assert first_eval < last_snapshot, f"first evaluation {first_eval}, last snapshot {last_snapshot}"


def test_cancel_stops_a_running_experiment(workdir: Path) -> None:
    grid = write_grid(workdir, "stopme", steps=50_000)
    _orch("submit", str(grid))
    running = _wait_for(lambda: (s := _status("stopme"))["snapshots"] >= 1 and s)
    out = _orch("cancel", "stopme")
    assert "cancelled" in out.stdout
    _wait_for(lambda: not _pid_alive(running["scheduler"]["pid"]), timeout=60)
    final = _status("stopme")
    assert final["status"] == "cancelled"
    assert final["scheduler"]["alive"] is False
    assert set(final["runs_by_status"]) <= {"cancelled", "finished"}


@pytest.mark.parametrize("command", ["status", "resume", "cancel", "report"])
def test_unknown_experiment_is_exit_2(command: str, workdir: Path) -> None:
    Database(os.environ["ORCH_DB_URL"]).dispose()  # an empty database: reading commands create none
    result = CliRunner().invoke(app, [command, "no-such-experiment"])
    assert result.exit_code == 2, result.output
    assert "no experiment named 'no-such-experiment'" in result.output
    assert "orch status" in result.output  # the hint


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie child of this test process counts as gone
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False
