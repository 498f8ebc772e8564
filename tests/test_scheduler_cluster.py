"""`orch submit/resume --address`, without a cluster: the address, the Ray job's entrypoint and
environment, and the errors for an address where no job server is (one line, exit 2, nothing written)."""

from __future__ import annotations

import shlex
import socket
from pathlib import Path

import pytest
from typer.testing import CliRunner

from orchestrator.cli import app
from orchestrator.errors import BadInputError
from orchestrator.scheduler.cluster import (
    ClusterUnreachableError,
    RayJob,
    connect,
    job_id_for,
    normalise_address,
    scheduler_entrypoint,
    scheduler_env,
    wait_until_running,
)
from orchestrator.settings import Settings

GRID = """
name: tiny
source: hopper
train: {algorithm: ppo, clip: [0.2], seed: 0, num_envs: 1, horizon: 32, batch_size: 32, epochs: 1,
        total_timesteps: 64}
evaluate: {episodes: 1, steps_per_seed: 10, targets: [hopper]}
"""


@pytest.mark.parametrize(
    ("given", "url"),
    [
        ("head", "http://head:8265"),
        ("head:9000", "http://head:9000"),
        ("http://10.0.0.5:8265/", "http://10.0.0.5:8265"),
        ("https://ray.example.org", "https://ray.example.org:8265"),
        ("  127.0.0.1:8266 ", "http://127.0.0.1:8266"),
        ("[::1]:8265", "http://[::1]:8265"),
    ],
)
def test_an_address_becomes_the_job_servers_url(given: str, url: str) -> None:
    assert normalise_address(given) == url


@pytest.mark.parametrize(
    ("given", "says"),
    [
        ("", "empty"),
        ("ray://head:10001", "ray://"),
        ("grpc://head:6379", "grpc://"),
        ("head:port", "port"),
        ("head:70000", "port"),
        ("http://head:8265/api/jobs", "only a host and a port"),
        ("http://:8265", "no host"),
        ("he ad:8265", "no host"),
    ],
)
def test_what_cannot_be_an_address_is_bad_input(given: str, says: str) -> None:
    with pytest.raises(BadInputError, match=says) as caught:
        normalise_address(given)
    assert caught.value.exit_code == 2 and "8265" in (caught.value.hint or "")


def test_the_job_id_names_the_experiment_and_differs_each_time() -> None:
    first, second = job_id_for("hopper grid/v2"), job_id_for("hopper grid/v2")
    assert first.startswith("orch-hopper-grid-v2-") and len(first) == len("orch-hopper-grid-v2-") + 8
    assert first != second
    assert all(c.isalnum() or c in "-_" for c in job_id_for("x" * 200 + "é"))


def test_the_entrypoint_runs_the_scheduler_recording_the_job_as_its_log() -> None:
    job = RayJob("http://head:8265", "orch-a-12345678")
    argv = shlex.split(scheduler_entrypoint("a b; rm -rf /", job, train_cpus=4))
    assert argv == [
        "python", "-m", "orchestrator.scheduler", "a b; rm -rf /",
        "--log-path", "ray-job:http://head:8265/orch-a-12345678", "--train-cpus", "4",
    ]  # fmt: skip
    assert RayJob.parse(job.ref) == job
    assert RayJob.parse("/home/me/orch-logs/a.log") is None and RayJob.parse(None) is None
    assert job.logs_command == "ray job logs --address http://head:8265 orch-a-12345678"


def test_the_job_environment_carries_the_urls_and_orch_settings_only() -> None:
    settings = Settings("postgresql://u:p@db/orch", "s3://bucket/orch", None, Path("/tmp/logs"))
    environ = {
        "ORCH_DB_URL": "sqlite:///elsewhere.db",
        "ORCH_S3_ENDPOINT_URL": "http://minio:9000",
        "ORCH_STORE_RETRY_S": "60",
        "ORCH_LOG_DIR": "/home/me/logs",
        "ORCH_EMPTY": "",
        "AWS_SECRET_ACCESS_KEY": "secret",
        "RAY_ADDRESS": "localhost:6379",
        "PATH": "/usr/bin",
    }
    assert scheduler_env(settings, environ) == {
        "ORCH_DB_URL": "postgresql://u:p@db/orch",
        "ORCH_STORE_URL": "s3://bucket/orch",
        "ORCH_S3_ENDPOINT_URL": "http://minio:9000",
        "ORCH_STORE_RETRY_S": "60",
    }


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_no_server_at_the_address_is_one_error_with_a_hint() -> None:
    with pytest.raises(ClusterUnreachableError, match="cannot reach Ray's job server") as caught:
        connect(f"http://127.0.0.1:{_closed_port()}")
    assert caught.value.exit_code == 2 and "--address" in (caught.value.hint or "")


def test_a_server_that_is_not_rays_is_one_error() -> None:
    import http.server
    import threading

    server = http.server.HTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with pytest.raises(ClusterUnreachableError, match="is not a Ray job server"):
            connect(f"http://127.0.0.1:{server.server_address[1]}")
    finally:
        server.shutdown()
        server.server_close()


SERVER_DB = "postgresql+psycopg://u@127.0.0.1:CLOSED/x"
"""a database server that is not there: an unreachable address is refused before the database is read"""


def _closed_address() -> str:
    return f"127.0.0.1:{_closed_port()}"


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--address", "ray://head:10001"], "is not a Ray job server"),
        (["--address", "head:8265", "--wait"], "give one of them"),
        (["--address", "127.0.0.1:8265", "--db", "sqlite:///orch.db"], "cannot write the SQLite file"),
        (["--address", "127.0.0.1:CLOSED", "--db", SERVER_DB], "cannot reach Ray"),
    ],
)
def test_submit_with_a_bad_address_writes_nothing_and_exits_2(
    extra: list[str], says: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ORCH_DB_URL", raising=False)
    (tmp_path / "grid.yaml").write_text(GRID)
    args = [a.replace("CLOSED", str(_closed_port())) for a in extra]
    result = CliRunner().invoke(app, ["submit", "grid.yaml", *args])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert says in lines[0] and lines[0].startswith("error:") and lines[1].startswith("hint:"), lines
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.yaml"], "nothing is created"


def test_resume_with_a_bad_address_changes_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from db.session import Database
    from orchestrator.experiments import record_grid
    from orchestrator.grid.spec import load_grid

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ORCH_DB_URL", raising=False)
    (tmp_path / "grid.yaml").write_text(GRID)
    db = Database(f"sqlite:///{tmp_path / 'orch.db'}")
    record_grid(db, load_grid(tmp_path / "grid.yaml"))
    before = (tmp_path / "orch.db").read_bytes()
    for address in ("ray://head:10001", _closed_address()):
        result = CliRunner().invoke(app, ["resume", "tiny", "--address", address])
        assert result.exit_code == 2, result.output
        assert result.output.startswith("error:") and "\nhint:" in result.output
    assert (tmp_path / "orch.db").read_bytes() == before
    db.dispose()


def test_waiting_for_the_job_reports_a_scheduler_that_ended_at_once(tmp_path: Path) -> None:
    from db.session import Database
    from orchestrator.experiments import record_grid
    from orchestrator.grid.spec import load_grid
    from orchestrator.scheduler.cluster import SchedulerJobError

    (tmp_path / "grid.yaml").write_text(GRID)
    settings = Settings(f"sqlite:///{tmp_path / 'orch.db'}", f"file://{tmp_path}/store", None, tmp_path)
    db = Database(settings.db_url)
    record_grid(db, load_grid(tmp_path / "grid.yaml"))
    db.dispose()

    class EndedJob:
        def get_job_status(self, job_id: str) -> str:
            return "FAILED"

        def get_job_logs(self, job_id: str) -> str:
            return "loading\nTraceback ...\nModuleNotFoundError: No module named 'orchestrator'\n"

    job = RayJob("http://head:8265", "orch-tiny-00000000")
    with pytest.raises(SchedulerJobError, match="ended at once: ModuleNotFoundError") as caught:
        wait_until_running(EndedJob(), settings, "tiny", job, timeout_s=10)
    assert job.logs_command in (caught.value.hint or "")


def test_status_shows_the_ray_job_a_scheduler_runs_as(workdir: Path) -> None:
    import json

    from db.models import Experiment, SchedulerProcess
    from db.session import Database
    from orchestrator.experiments import record_grid
    from orchestrator.grid.spec import load_grid

    (workdir / "grid.yaml").write_text(GRID)
    db = Database(f"sqlite:///{workdir / 'orch.db'}")
    record_grid(db, load_grid(workdir / "grid.yaml"))
    job = RayJob("http://head:8265", "orch-tiny-0a1b2c3d")
    with db.session() as s:
        exp = s.query(Experiment).one()
        s.add(SchedulerProcess(experiment_id=exp.id, host="head-node", pid=4321, log_path=job.ref))
    db.dispose()
    runner = CliRunner()
    data = json.loads(runner.invoke(app, ["status", "tiny", "--json"]).stdout)
    assert data["scheduler"]["ray_job"] == {"id": job.job_id, "address": job.address}
    assert data["scheduler"]["alive"] and data["scheduler"]["host"] == "head-node"
    text = runner.invoke(app, ["status", "tiny"]).stdout
    assert f"Ray job {job.job_id}" in text and job.logs_command in text
    listing = runner.invoke(app, ["status"]).stdout
    assert job.job_id in listing, listing
