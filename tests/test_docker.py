"""docker/compose.yaml and docker/Dockerfile agree with the settings the code reads (Docker itself cannot
run here; tests/test_cluster.py runs the same topology natively)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from urllib.parse import urlparse

import pytest
import yaml
from sqlalchemy.engine import make_url
from typer.testing import CliRunner

from db.objectfs import ENDPOINT_ENV, RETRY_ENV
from db.session import driver_url
from orchestrator.cli import app
from orchestrator.settings import Settings

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
SERVICES = COMPOSE["services"]
ENV = SERVICES["ray-head"]["environment"]


def _container_ports(service: str) -> set[int]:
    return {int(str(p).split(":")[-1]) for p in SERVICES[service].get("ports", [])}


def _command(service: str) -> str:
    command = SERVICES[service]["command"]
    return command if isinstance(command, str) else shlex.join(command)


def test_the_topology() -> None:
    assert {"postgres", "s3", "ray-head", "ray-worker", "orch"} <= set(SERVICES)
    for name in ("ray-head", "ray-worker", "orch", "db-upgrade"):
        assert SERVICES[name]["environment"] == ENV, f"{name} is wired like the others"
        assert SERVICES[name]["build"]["dockerfile"] == "docker/Dockerfile"
    worker = SERVICES["ray-worker"]
    assert "container_name" not in worker and "ports" not in worker, "workers must scale (--scale)"


def test_every_orch_variable_is_one_the_code_reads() -> None:
    sources = "".join(
        p.read_text() for d in ("orchestrator", "db", "workers") for p in (ROOT / d).rglob("*.py")
    )
    read = set(re.findall(r"ORCH_[A-Z0-9_]+", sources))
    assert {"ORCH_DB_URL", "ORCH_STORE_URL", ENDPOINT_ENV, RETRY_ENV} <= read
    written = {k for k in ENV if k.startswith("ORCH_")}
    assert written <= read, f"compose sets variables no code reads: {written - read}"
    assert {"ORCH_DB_URL", "ORCH_STORE_URL", ENDPOINT_ENV, "RAY_ADDRESS"} <= set(ENV)


def test_the_settings_point_at_the_services(monkeypatch: pytest.MonkeyPatch) -> None:
    for key, value in ENV.items():
        monkeypatch.setenv(key, str(value))
    settings = Settings.resolve()

    db = make_url(driver_url(settings.db_url))
    assert db.get_driver_name() == "psycopg"  # installed with orch
    postgres = SERVICES["postgres"]["environment"]
    assert db.host == "postgres" and db.port in _container_ports("postgres") | {5432}
    assert (db.username, db.password, db.database) == (
        postgres["POSTGRES_USER"], postgres["POSTGRES_PASSWORD"], postgres["POSTGRES_DB"]
    )  # fmt: skip

    endpoint = urlparse(ENV[ENDPOINT_ENV])
    assert endpoint.hostname == "s3" and endpoint.port in _container_ports("s3")
    assert f"--address :{endpoint.port}" in _command("s3")
    minio = SERVICES["s3"]["environment"]
    assert (ENV["AWS_ACCESS_KEY_ID"], ENV["AWS_SECRET_ACCESS_KEY"]) == (
        minio["MINIO_ROOT_USER"], minio["MINIO_ROOT_PASSWORD"]
    )  # fmt: skip
    store = urlparse(settings.store_url)
    assert store.scheme == "s3"
    bucket_command = _command("s3-bucket")
    assert f"local/{store.netloc}" in bucket_command and ENV[ENDPOINT_ENV] in bucket_command

    ray_host, ray_port = settings.ray_address.split(":")
    assert ray_host == "ray-head" and int(ray_port) in _container_ports("ray-head")
    assert f"--port={ray_port}" in _command("ray-head") and "--head" in _command("ray-head")
    assert "--address=$$RAY_ADDRESS" in _command("ray-worker")


def test_the_one_shot_services_run_commands_that_exist() -> None:
    command = SERVICES["db-upgrade"]["command"]
    assert command[:3] == ["orch", "db", "upgrade"]
    assert CliRunner().invoke(app, [*command[1:], "--help"]).exit_code == 0
    assert SERVICES["ray-head"]["depends_on"]["db-upgrade"]["condition"] == "service_completed_successfully"


def test_the_image_installs_every_package() -> None:
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    pyproject = (ROOT / "pyproject.toml").read_text()
    packages = re.search(r"include = \[(.*?)\]", pyproject).group(1)
    for package in re.findall(r'"(\w+)\*"', packages):
        assert f"COPY {package} ./{package}" in dockerfile
    assert "RUN pip install ." in dockerfile
    assert (ROOT / "db" / "migrations" / "versions").is_dir()  # inside db/, so in the image
