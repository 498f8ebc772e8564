"""One scheduler per experiment: the lease, its fencing, and what `orch status` says when one dies."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import text
from typer.testing import CliRunner

from db.lease import LEASE_TTL_S, LeaseHeldError, LeaseLostError
from db.models import utcnow
from db.queries import SchedulerInfo
from db.session import Database
from orchestrator.cli import app
from orchestrator.experiments import record_grid
from orchestrator.grid.spec import load_grid
from orchestrator.scheduler.recorder import Recorder
from workers.jobs import IterationResult

GRID = """
name: leased
source: hopper
train:
  algorithm: ppo
  seed: 0
  num_envs: 2
  horizon: 32
  batch_size: 32
  total_timesteps: 640
evaluate:
  episodes: 1
  steps_per_seed: 10
  targets: [hopper]
"""

# A scheduler process whose training job is a fake that takes SECONDS per iteration (no Ray, no torch
# work): it holds the experiment for as long as the test needs.
SCHEDULER = textwrap.dedent(
    """
    import sys, time
    from orchestrator.scheduler.daemon import main
    from orchestrator.scheduler.inprocess import InProcessBackend
    from workers.jobs import IterationResult

    class Slow:
        def __init__(self, config, store_url, resume_uri):
            self.i = 0
        def run_iterations(self, n):
            time.sleep(float(sys.argv[2]))
            self.i += 1
            return [IterationResult(self.i, self.i * 64, {"train_return": 1.0}, ())]

    sys.exit(main([sys.argv[1]], backend=InProcessBackend(trainer_factory=Slow)))
    """
)


@pytest.fixture
def db(workdir: Path) -> Database:
    (workdir / "grid.yaml").write_text(GRID)
    database = Database(os.environ["ORCH_DB_URL"])
    record_grid(database, load_grid(workdir / "grid.yaml"))
    yield database
    database.dispose()


def start_scheduler(seconds_per_iteration: float) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", SCHEDULER, "leased", str(seconds_per_iteration)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def status() -> dict:
    result = CliRunner().invoke(app, ["status", "leased", "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.output)


def wait_for(predicate, timeout: float = 120.0):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError("timed out")


def test_of_two_schedulers_started_at_once_one_runs_and_the_other_exits_2(db: Database) -> None:
    first, second = start_scheduler(0.5), start_scheduler(0.5)
    try:
        outs = [p.communicate(timeout=300)[0] for p in (first, second)]
    finally:
        for p in (first, second):
            p.kill()
    codes = sorted(p.returncode for p in (first, second))
    assert codes == [0, 2], outs
    winner, loser = (first, second) if first.returncode == 0 else (second, first)
    refusal = outs[(first, second).index(loser)]
    assert f"experiment leased is being run by pid {winner.pid} on " in refusal
    with db.session() as s:
        # every iteration trained and written once
        per_iteration = (
            s.execute(text("SELECT count(*) FROM train_metrics GROUP BY iteration")).scalars().all()
        )
        attempts = s.execute(text("SELECT attempts FROM runs")).scalar_one()
    assert per_iteration == [1] * 10 and attempts == 1


def test_resume_refuses_while_a_scheduler_runs_and_status_sees_a_kill_9(db: Database) -> None:
    proc = start_scheduler(30.0)
    try:
        running = wait_for(lambda: (s := status())["status"] == "running" and s["scheduler"]["alive"] and s)
        assert running["scheduler"]["pid"] == proc.pid
        refused = CliRunner().invoke(app, ["resume", "leased"])
        assert refused.exit_code == 2
        assert f"experiment leased is being run by pid {proc.pid} on " in refused.output
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        killed = time.monotonic()
        after = wait_for(lambda: (s := status())["status"] == "interrupted" and s)
        assert time.monotonic() - killed < 2 * 2.0  # within two heartbeats
        assert after["scheduler"]["alive"] is False
    finally:
        proc.kill()
        proc.wait()


def test_a_scheduler_whose_lease_was_taken_over_writes_nothing(db: Database) -> None:
    old = Recorder(db, "leased")
    old.load()
    run_id = old.start_run(1)
    assert not isinstance(run_id, str)
    # the old scheduler ran on another host and stopped renewing (SIGSTOP, a network partition ...)
    with db.session() as s:
        s.execute(
            text("UPDATE experiment_leases SET host = 'elsewhere', renewed_at = :t"),
            {"t": utcnow() - timedelta(seconds=LEASE_TTL_S + 1)},
        )
    new = Recorder(db, "leased")
    new.load()
    assert new.token == old.token + 1
    with pytest.raises(LeaseLostError):
        old.record_iterations(1, [IterationResult(1, 64, {"train_return": 1.0}, ())], "node")
    with pytest.raises(LeaseLostError):
        old.heartbeat()  # and it stays refused: it knows it lost the lease
    with db.session() as s:
        assert s.execute(text("SELECT count(*) FROM train_metrics")).scalar_one() == 0
    new.record_iterations(1, [IterationResult(1, 64, {"train_return": 1.0}, ())], "node")
    with db.session() as s:
        assert s.execute(text("SELECT count(*) FROM train_metrics")).scalar_one() == 1


def test_a_live_lease_is_not_taken_and_a_released_one_is(db: Database) -> None:
    first = Recorder(db, "leased")
    first.load()
    with pytest.raises(LeaseHeldError, match=f"being run by pid {os.getpid()} on "):
        Recorder(db, "leased").load()
    first.mark_stopped()
    again = Recorder(db, "leased")
    again.load()
    assert again.token == 2  # the token goes on counting: the first holder's writes stay refused


def test_concurrent_takes_give_one_lease(db: Database) -> None:
    recorders = [Recorder(db, "leased") for _ in range(4)]
    outcomes: list[str] = []

    def take(r: Recorder) -> None:
        try:
            r.load()
            outcomes.append("held")
        except LeaseHeldError:
            outcomes.append("refused")

    threads = [threading.Thread(target=take, args=(r,)) for r in recorders]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(outcomes) == ["held", "refused", "refused", "refused"]


def test_a_scheduler_is_dead_when_its_process_is_here_and_when_its_lease_expired_elsewhere() -> None:
    now = utcnow()
    gone = subprocess.Popen(["true"])
    gone.wait()

    def info(age: float, host: str = "elsewhere", pid: int = 1) -> SchedulerInfo:
        return SchedulerInfo(pid, host, None, now, now - timedelta(seconds=age), None)

    assert info(0.5).alive and not info(LEASE_TTL_S + 0.5).alive
    here = socket.gethostname()
    assert info(3600, host=here, pid=os.getpid()).alive  # its process runs: a stopped clock is no death
    assert not info(0.0, host=here, pid=gone.pid).alive


def test_a_detached_scheduler_starts_ray_without_walking_its_exiting_parents(
    db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`orch submit` returns once its detached scheduler holds the lease, before that scheduler calls
    `ray.init`, whose `uv run` detection walks the parent processes: with the parent gone it raised
    psutil.NoSuchProcess. The detached scheduler starts with that detection off."""
    from orchestrator.scheduler import daemon
    from orchestrator.settings import Settings

    seen: dict[str, str] = {}

    class Finished:
        pid = 0

        def __init__(self, *args: object, env: dict[str, str], **kwargs: object) -> None:
            seen.update(env)

        def poll(self) -> int:
            return 0  # nothing to do: spawn_detached returns at once

    monkeypatch.delenv(daemon.UV_HOOK_ENV, raising=False)
    monkeypatch.setattr(daemon.subprocess, "Popen", Finished)
    daemon.spawn_detached(Settings.resolve(), "leased")
    assert seen[daemon.UV_HOOK_ENV] == "0"
    monkeypatch.setenv(daemon.UV_HOOK_ENV, "1")  # a user's own choice is kept
    daemon.spawn_detached(Settings.resolve(), "leased")
    assert seen[daemon.UV_HOOK_ENV] == "1"
