"""Faults on a real Ray cluster, with the scheduler itself running on it as a Ray job (`orch submit
--address`): a worker node dies mid-run, then the scheduler is killed and `orch resume --address` takes
over. The experiment ends with every snapshot and evaluation of the grid, each once.

The cluster is a head that runs only the dashboard and the scheduler (no CPUs, as docs/cluster.md
advises) and two worker nodes of one CPU each, so every training job runs on a worker node: the test
kills whichever worker node holds the run that is training (its raylet and every process under it, kill
-9 at once, as a lost machine), and the run continues on the other. A wait that times out shows the
runs table, `orch status`, and the tail of the scheduler's logs.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from services import PostgresServer, RayCluster, ray_cluster
from sqlalchemy import text
from typer.testing import CliRunner

from db.session import Database
from orchestrator.cli import app
from orchestrator.grid.spec import load_grid

pytestmark = pytest.mark.slow

NAME = "faults"
ITERATIONS = 20  # 20480 steps / (2 envs x 512)
GRID = f"""
name: {NAME}
source: hopper
train:
  algorithm: ppo
  clip: [0.1, 0.2]
  seed: 0
  num_envs: 2
  horizon: 512
  batch_size: 256
  epochs: 1
  total_timesteps: {ITERATIONS * 1024}
  snapshot_every: 1
evaluate:
  episodes: 1
  steps_per_seed: 100
  batch: 10
  targets:
    - hopper
    - {{env: hopper, torso_mass: 6}}
"""


def _rows(db: Database, sql: str, **params: Any) -> list[tuple]:
    with db.session() as s:
        return [tuple(r) for r in s.execute(text(sql), params)]


class Experiment:
    """The CLI as a user runs it, and what a failed wait needs to show."""

    def __init__(self, env: dict[str, str], cwd: Path, db: Database, cluster: RayCluster) -> None:
        self.env, self.cwd, self.db, self.cluster = env, cwd, db, cluster
        self.jobs: list[str] = []

    def orch(self, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "orchestrator.cli", *args],
            env=self.env, cwd=self.cwd, capture_output=True, text=True, timeout=timeout,
        )  # fmt: skip

    def status(self) -> dict[str, Any]:
        """`orch status EXP --json`, in this process (the database from this process's environment)."""
        out = CliRunner().invoke(app, ["status", NAME, "--json"])
        assert out.exit_code == 0, out.output
        return json.loads(out.stdout)

    def start(self, *command: str) -> str:
        """`orch submit/resume ... --address`: the Ray job id it printed."""
        submit = command[0] == "submit"
        out = self.orch(*command, "--address", self.cluster.dashboard or "", *(["--json"] if submit else []))
        assert out.returncode == 0, f"{command}: {out.stdout}{out.stderr}\n{self.state()}"
        job = json.loads(out.stdout)["ray_job"]["id"] if submit else _job_in(out.stdout)
        assert job.startswith(f"orch-{NAME}-"), out.stdout
        self.jobs.append(job)
        return job

    def state(self) -> str:
        """The runs, the scheduler as `orch status` sees it, the scheduler jobs' logs (tails)."""
        parts = []
        try:
            runs = _rows(
                self.db,
                "SELECT id, status, node, iterations_done, attempts, error FROM runs ORDER BY id",
            )
            parts.append("runs (id, status, node, iterations_done, attempts, error):")
            parts += [f"  {r}" for r in runs]
            parts.append(f"raylets (node id: index, pid): {self.cluster.raylets()}")
        except Exception as exc:
            parts.append(f"runs: unreadable ({exc})")
        try:
            status = self.status()
            parts.append(f"status {status['status']}, scheduler {status['scheduler']}")
        except Exception as exc:
            parts.append(f"orch status failed: {exc}")
        from ray.job_submission import JobSubmissionClient

        for job in self.jobs:
            try:
                client = JobSubmissionClient(self.cluster.dashboard)
                logs = client.get_job_logs(job)
                parts.append(f"Ray job {job} ({client.get_job_status(job)}), its log's tail:\n{logs[-4000:]}")
            except Exception as exc:
                parts.append(f"Ray job {job}: logs unreadable ({exc})")
        return "\n".join(parts)

    def wait_for(self, what: str, condition: Callable[[], Any], timeout_s: float) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = condition()
            if found:
                return found
            time.sleep(0.5)
        pytest.fail(f"timed out after {timeout_s:.0f}s waiting for {what}\n{self.state()}", pytrace=False)


def _job_in(output: str) -> str:
    """The job id in `orch resume --address`'s line `scheduler submitted as Ray job ID on ADDRESS`."""
    for line in output.splitlines():
        if "Ray job" in line:
            return line.split("Ray job", 1)[1].split()[0]
    raise AssertionError(f"no Ray job id in: {output}")


def _running_on_worker(x: Experiment, head: str) -> tuple[int, str, int] | None:
    """A run training on a worker node with most of its iterations ahead: (run id, node id, iterations)."""
    rows = _rows(
        x.db,
        "SELECT id, node, iterations_done FROM runs WHERE status = 'running' AND iterations_done >= 1 "
        "AND iterations_done <= :most ORDER BY iterations_done",
        most=ITERATIONS - 4,
    )
    for run_id, node, done in rows:
        for node_id, (index, _) in x.cluster.raylets().items():
            if index > 0 and node and node.endswith("/" + node_id[:12]) and node_id != head:
                return run_id, node_id, done
    return None


def test_the_scheduler_as_a_ray_job_survives_a_dead_node_and_its_own_death(
    postgres: PostgresServer, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db_url = postgres.new_database()
    monkeypatch.setenv("ORCH_DB_URL", db_url)
    monkeypatch.setenv("ORCH_STORE_URL", f"file://{tmp_path / 'store'}")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    env = dict(os.environ)
    grid_path = tmp_path / "grid.yaml"
    grid_path.write_text(GRID)
    grid = load_grid(grid_path)
    targets = grid.evaluate.targets
    started = time.monotonic()
    db = Database(db_url, create=False)
    with ray_cluster(nodes=3, cpus_per_node=1, head_cpus=0, dashboard=True) as cluster:
        x = Experiment(env, tmp_path, db, cluster)
        head = next(node_id for node_id, (index, _) in cluster.raylets().items() if index == 0)

        # a. the scheduler runs on the cluster: the submitting process has exited, the scheduler lives
        first_job = x.start("submit", str(grid_path))
        status = x.status()
        assert status["scheduler"]["alive"], x.state()
        assert status["scheduler"]["ray_job"]["id"] == first_job, status["scheduler"]
        assert status["scheduler"]["host"] == socket.gethostname()

        # b. the worker node a run trains on dies: the run goes on on the other worker
        run_id, dead_node, done_at_kill = x.wait_for(
            "a run training on a worker node", lambda: _running_on_worker(x, head), 300
        )
        killed_pids = cluster.kill_node(dead_node)
        assert len(killed_pids) > 1, killed_pids  # the raylet and the worker training the run

        def moved() -> bool:
            rows = _rows(x.db, "SELECT node, iterations_done FROM runs WHERE id = :id", id=run_id)
            node, done = rows[0]
            return bool(node) and not node.endswith("/" + dead_node[:12]) and done > done_at_kill

        x.wait_for(f"run {run_id} training on from iteration {done_at_kill} on the other node", moved, 300)

        # c. the scheduler dies (at once: the run may still be training): status says so within a few
        # heartbeats, and a resume finishes the work
        pid, left = _rows(
            db,
            "SELECT (SELECT pid FROM schedulers ORDER BY id DESC LIMIT 1), "
            "(SELECT count(*) FROM runs WHERE status <> 'finished')",
        )[0]
        os.kill(pid, signal.SIGKILL)
        killed = time.monotonic()
        evaluated = _rows(db, "SELECT count(*) FROM evaluations")[0][0]
        assert left or evaluated < len(grid.runs) * ITERATIONS * len(grid.evaluate.targets), "work is left"
        x.wait_for(
            "orch status to show the scheduler dead",
            lambda: (s := x.status())["status"] == "interrupted" and not s["scheduler"]["alive"],
            90,
        )
        noticed_s = time.monotonic() - killed
        second_job = x.start("resume", NAME)
        assert second_job != first_job
        x.wait_for(
            "the resumed experiment to finish",
            lambda: x.status()["status"] in ("finished", "failed", "cancelled"),
            420,
        )
        final = x.status()
        assert final["status"] == "finished", x.state()
        assert not final["scheduler"]["alive"] and final["scheduler"]["ray_job"]["id"] == second_job
        attempts = _rows(db, "SELECT attempts FROM runs WHERE id = :id", id=run_id)[0][0]
        assert attempts >= 1, f"run {run_id}'s training job failed with its node\n{x.state()}"
        nodes = {n for (n,) in _rows(db, "SELECT DISTINCT node FROM evaluations")}
        assert not any(n.endswith("/" + head[:12]) for n in nodes if n), "the head runs no jobs"
        shown = x.state()  # what a failed wait shows
        assert "runs (id, status, node" in shown and f"Ray job {second_job}" in shown, shown
    elapsed = time.monotonic() - started

    keys = [r.key for r in grid.runs]
    want_snapshots = {(key, "protagonist", i) for key in keys for i in range(1, ITERATIONS + 1)}
    want_evaluations = {(key, i, t) for key in keys for i in range(1, ITERATIONS + 1) for t in targets}
    snapshots = _rows(
        db,
        "SELECT r.key, lower(s.role::text), s.iteration FROM snapshots s JOIN runs r ON r.id = s.run_id",
    )
    evaluations = _rows(
        db,
        "SELECT r.key, s.iteration, t.name FROM evaluations e JOIN snapshots s ON s.id = e.snapshot_id "
        "JOIN runs r ON r.id = s.run_id JOIN target_envs t ON t.id = e.target_env_id",
    )
    assert len(snapshots) == len(set(snapshots)) and set(snapshots) == want_snapshots
    assert len(evaluations) == len(set(evaluations)), "no evaluation is recorded twice"
    assert set(evaluations) == want_evaluations
    assert {s for (s,) in _rows(db, "SELECT status FROM runs")} == {"finished"}
    db.dispose()
    print(
        f"took {elapsed:.0f}s; the scheduler was killed with {left} runs unfinished, {evaluated} evaluations "
        f"done; orch status showed it dead after {noticed_s:.1f}s"
    )
