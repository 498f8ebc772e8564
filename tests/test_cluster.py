"""The distributed topology, for real on this machine: a two-node Ray cluster (`ray start --head`, then a
second `ray start --address=...` with its own CPU and temp dir), a PostgreSQL results database and an S3
store (moto's server), wired by environment variables only as in docker/compose.yaml. The S3 server
goes away for a while mid-experiment; the jobs' store calls wait for it and the experiment completes.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import boto3
import pytest
from services import S3_ENV, PostgresServer, S3Server, ray_cluster
from sqlalchemy import text

from db.session import Database

pytestmark = pytest.mark.slow

GRID = """
name: cluster
source: hopper
train:
  algorithm: ppo
  clip: [0.1, 0.2]
  seed: 0
  num_envs: 2
  horizon: 64
  batch_size: 64
  epochs: 1
  total_timesteps: 768
  snapshot_every: 1
evaluate:
  episodes: 2
  steps_per_seed: 1000
  batch: 1
  targets:
    - hopper
    - {env: hopper, torso_mass: 6}
"""
RUNS, ITERATIONS, TARGETS = 2, 6, 2  # 768 steps / (2 envs x 64)

# `orch submit --wait` as a script, with both runs training at once (by default one CPU of the two
# is left to evaluation, and both runs could train one after the other on the same node)
DRIVER = """
import sys
from db.session import Database
from orchestrator.experiments import record_grid
from orchestrator.scheduler import Scheduler
from orchestrator.settings import Settings
from orchestrator.grid.spec import load_grid

settings = Settings.resolve()
db = Database(settings.db_url)
grid = load_grid(sys.argv[1])
record_grid(db, grid)
status = Scheduler(db, settings, grid.name, train_cpus=1, max_training_jobs=2).run()
print("scheduler:", status)
sys.exit(0 if status == "finished" else 1)
"""


def _rows(db_url: str, sql: str) -> list[tuple]:
    database = Database(db_url, create=False)
    try:
        with database.session() as s:
            return [tuple(r) for r in s.execute(text(sql))]
    finally:
        database.dispose()


def _store_outage(db_url: str, s3: S3Server, done: threading.Event, seconds: float) -> None:
    """Take the store away for `seconds` once the first snapshots are recorded."""
    deadline = time.monotonic() + 600
    while not done.is_set() and time.monotonic() < deadline:
        try:
            if _rows(db_url, "SELECT count(*) FROM snapshots")[0][0] >= 2:
                break
        except Exception:  # the schema is not there yet
            pass
        time.sleep(0.5)
    s3.stop()
    try:
        done.wait(seconds)
    finally:
        s3.start()


def test_a_grid_trains_and_evaluates_on_both_nodes_with_postgres_and_s3(
    postgres: PostgresServer, s3: S3Server, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db_url = postgres.new_database()
    bucket = s3.new_bucket()
    store_url = f"s3://{bucket}/orch"
    env = {
        **os.environ,
        **S3_ENV,
        "ORCH_DB_URL": db_url,
        "ORCH_STORE_URL": store_url,
        "ORCH_S3_ENDPOINT_URL": s3.endpoint,
        "ORCH_LOG_DIR": str(tmp_path / "logs"),
    }
    (tmp_path / "grid.yaml").write_text(GRID)
    monkeypatch.setenv("ORCH_S3_ENDPOINT_URL", s3.endpoint)  # the nodes inherit it (and S3_ENV)
    with ray_cluster(nodes=2, cpus_per_node=1) as cluster:
        done = threading.Event()
        outage = threading.Thread(target=_store_outage, args=(db_url, s3, done, 15.0), daemon=True)
        outage.start()
        try:
            submit = subprocess.run(
                [sys.executable, "-c", DRIVER, str(tmp_path / "grid.yaml")],
                env={**env, "RAY_ADDRESS": cluster.address}, cwd=tmp_path, capture_output=True, text=True,
                timeout=900,
            )  # fmt: skip
        finally:
            done.set()
            outage.join()
        worker_logs = cluster.log_text()
    assert submit.returncode == 0, submit.stdout[-3000:] + submit.stderr[-3000:]

    host = socket.gethostname()
    nodes = {f"{host}/{node_id[:12]}" for node_id in cluster.node_ids}
    runs = _rows(db_url, "SELECT status, node, iterations_done FROM runs")
    assert sorted(r[0] for r in runs) == ["finished"] * RUNS
    assert all(r[2] == ITERATIONS for r in runs)
    assert {r[1] for r in runs} == nodes, "each node trained one run (one CPU each)"
    evaluations = _rows(db_url, "SELECT node, count(*) FROM evaluations GROUP BY node")
    assert sum(n for _, n in evaluations) == RUNS * ITERATIONS * TARGETS
    assert {node for node, _ in evaluations} == nodes, f"evaluations ran on {evaluations}"

    uris = [u for (u,) in _rows(db_url, "SELECT uri FROM snapshots")]
    assert len(uris) == RUNS * ITERATIONS and all(u.startswith(f"s3://{bucket}/orch/objects/") for u in uris)
    client = boto3.client("s3", endpoint_url=s3.endpoint, region_name=S3_ENV["AWS_DEFAULT_REGION"])
    keys = {o["Key"] for o in client.list_objects_v2(Bucket=bucket).get("Contents", [])}
    assert {u.removeprefix(f"s3://{bucket}/") for u in uris} <= keys
    assert not any(k.endswith(".tmp") for k in keys), "no temporary object is left behind"
    assert "store unreachable" in worker_logs, "the outage came while jobs were using the store"
