"""The scheduler as a Ray job: `orch submit GRID --address ADDR` and `orch resume EXP --address ADDR`.

ADDR is the address of the cluster's Ray job server (the dashboard, port 8265), as `ray job submit
--address` takes it: ``http://head:8265``, ``head:8265`` or just ``head``. The scheduler then runs on the
cluster (on the head node, taking no CPU there) as the entrypoint `python -m orchestrator.scheduler EXP`,
so it outlives the terminal and the machine it was submitted from. It reaches the database and the store
through the URLs passed in the job's environment; Ray points it at its own cluster (`RAY_ADDRESS`).

The scheduler records where its log is as a `RayJob` reference (`ray-job:ADDRESS/JOB_ID`), so `orch
status` shows the job id and the `ray job logs` command from any machine that reaches the database.
"""

from __future__ import annotations

import os
import re
import shlex
import socket
import uuid
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

from orchestrator.errors import BadInputError, OrchError
from orchestrator.settings import Settings

if TYPE_CHECKING:
    from ray.job_submission import JobSubmissionClient

DEFAULT_JOB_PORT = 8265
"""the Ray dashboard's port, where its job server listens"""
CONNECT_TIMEOUT_S = 10.0
START_TIMEOUT_S = 180.0
"""how long `orch submit --address` waits for the scheduler to take the experiment over"""
JOB_REF_PREFIX = "ray-job:"
PASSED_VARIABLES_EXCLUDED = frozenset({"ORCH_LOG_DIR"})
"""ORCH_* variables of the submitting machine not passed to the job (a local path; the job logs to Ray)"""
_HOST = re.compile(r"^[A-Za-z0-9.\-_\[\]:]+$")


class ClusterUnreachableError(OrchError):
    """The Ray job server at the given address cannot be reached (or is not one)."""

    exit_code = 2


class SchedulerJobError(OrchError):
    """The scheduler's Ray job ended before it took the experiment over."""


@dataclass(frozen=True)
class RayJob:
    """A scheduler running as a Ray job: the job server's address and the job's submission id."""

    address: str
    job_id: str

    @property
    def ref(self) -> str:
        """What the scheduler records as its log location."""
        return f"{JOB_REF_PREFIX}{self.address}/{self.job_id}"

    @property
    def logs_command(self) -> str:
        return f"ray job logs --address {self.address} {self.job_id}"

    @classmethod
    def parse(cls, ref: str | None) -> RayJob | None:
        """The job a recorded log location names; None for a log file."""
        if not ref or not ref.startswith(JOB_REF_PREFIX):
            return None
        address, _, job_id = ref[len(JOB_REF_PREFIX) :].rpartition("/")
        return cls(address, job_id) if address and job_id else None


def normalise_address(address: str) -> str:
    """The job server's URL: ``http://host:port`` (scheme and port added where left out).

    Raises BadInputError for what cannot be one: empty, a ``ray://`` client address, another scheme, no
    host, a bad port.
    """
    text = address.strip().rstrip("/")
    hint = (
        "--address is the Ray dashboard's address, as `ray job submit --address` takes it: http://HEAD:8265"
    )
    if not text:
        raise BadInputError("--address is empty", hint=hint)
    if "://" not in text:
        text = f"http://{text}"
    parts = urlsplit(text)
    if parts.scheme not in ("http", "https"):
        raise BadInputError(f"--address {address!r}: {parts.scheme}:// is not a Ray job server", hint=hint)
    if parts.path or parts.query or parts.fragment or parts.username:
        raise BadInputError(f"--address {address!r}: expected only a host and a port", hint=hint)
    try:
        port = parts.port
    except ValueError:
        raise BadInputError(
            f"--address {address!r}: the port is not a number from 1 to 65535", hint=hint
        ) from None
    host = parts.hostname
    if not host or not _HOST.match(host) or port == 0:
        raise BadInputError(f"--address {address!r}: no host and port there", hint=hint)
    if ":" in host:
        host = f"[{host}]"
    return f"{parts.scheme}://{host}:{port or DEFAULT_JOB_PORT}"


def job_id_for(experiment: str) -> str:
    """A new submission id for the experiment's scheduler: ``orch-<experiment>-<8 hex digits>``."""
    name = re.sub(r"[^A-Za-z0-9_-]+", "-", experiment).strip("-")[:48] or "experiment"
    return f"orch-{name}-{uuid.uuid4().hex[:8]}"


def scheduler_entrypoint(experiment: str, job: RayJob, *, train_cpus: int) -> str:
    """The job's command line: the scheduler of one experiment, recording the job as its log."""
    args = ["python", "-m", "orchestrator.scheduler", experiment, "--log-path", job.ref]
    return shlex.join([*args, "--train-cpus", str(train_cpus)])


def scheduler_env(settings: Settings, environ: dict[str, str] | None = None) -> dict[str, str]:
    """The job's environment: the database and store URLs, and the orch settings set here.

    The AWS credentials are not passed: the cluster's nodes have their own (every node that trains or
    evaluates needs them already).
    """
    environ = dict(os.environ if environ is None else environ)
    env = {
        k: v for k, v in environ.items() if k.startswith("ORCH_") and k not in PASSED_VARIABLES_EXCLUDED and v
    }
    env["ORCH_DB_URL"] = settings.db_url
    env["ORCH_STORE_URL"] = settings.store_url
    return env


def check_reachable_settings(settings: Settings) -> None:
    """A scheduler on the cluster writes the database: a SQLite file on this machine will not do."""
    if settings.db_url.startswith("sqlite"):
        raise BadInputError(
            "--address runs the scheduler on the cluster, which cannot write the SQLite file "
            + settings.db_url,
            hint="give a database server the cluster reaches: ORCH_DB_URL=postgresql://user:password@db-host/orch",
        )


def connect(address: str) -> JobSubmissionClient:
    """A client of the job server at `address` (normalised); ClusterUnreachableError if there is none."""
    parts = urlsplit(address)
    hint = (
        "start the cluster with its dashboard (`ray start --head --dashboard-host 0.0.0.0`) and give "
        f"--address http://HEAD:{DEFAULT_JOB_PORT} (Ray's job server, not the GCS port 6379)"
    )
    try:
        with socket.create_connection((parts.hostname, parts.port), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise ClusterUnreachableError(
            f"cannot reach Ray's job server at {address}: {exc}", hint=hint
        ) from None
    from ray.job_submission import JobSubmissionClient

    try:
        return JobSubmissionClient(address)
    except Exception as exc:  # Ray raises ConnectionError, RuntimeError or requests' errors
        raise ClusterUnreachableError(
            f"{address} is not a Ray job server: {_last_line(exc)}", hint=hint
        ) from None


def submit_scheduler(
    client: JobSubmissionClient,
    address: str,
    settings: Settings,
    experiment: str,
    *,
    train_cpus: int = 1,
) -> tuple[RayJob, bool]:
    """Submit the experiment's scheduler as a Ray job and wait until it holds the experiment: the job,
    and False if it was still starting after START_TIMEOUT_S (the cluster may be busy).

    Raises LeaseHeldError if another scheduler has it, SchedulerJobError if the job ends first.
    """
    job = RayJob(address, job_id_for(experiment))
    try:
        client.submit_job(
            entrypoint=scheduler_entrypoint(experiment, job, train_cpus=train_cpus),
            submission_id=job.job_id,
            runtime_env={"env_vars": scheduler_env(settings)},
            entrypoint_num_cpus=0,
            metadata={"orch_experiment": experiment},
        )
    except Exception as exc:
        raise ClusterUnreachableError(
            f"the job server at {address} refused the scheduler: {_last_line(exc)}"
        ) from None
    return job, wait_until_running(client, settings, experiment, job)


def wait_until_running(
    client: Any, settings: Settings, experiment: str, job: RayJob, timeout_s: float = START_TIMEOUT_S
) -> bool:
    """Until the job's scheduler holds the experiment (True), or `timeout_s` passed with the job still
    pending or starting (False). Raises if the job ends first without having finished the work."""
    from db.lease import LeaseHeldError
    from orchestrator.scheduler.starting import Seen, wait_for_scheduler

    def started(seen: Seen) -> bool:
        if seen.latest is not None and seen.latest.log_path == job.ref:
            return True
        status = str(_status(client, job.job_id))
        if status.endswith("SUCCEEDED"):
            return True
        if status.endswith(("FAILED", "STOPPED")):
            last = _log_tail(client, job.job_id)
            if seen.holder is not None and "is being run by" in last:
                raise LeaseHeldError(experiment, seen.holder.pid, seen.holder.host)
            raise SchedulerJobError(
                f"the scheduler's Ray job {job.job_id} ended at once: {last}",
                hint=f"`{job.logs_command}` shows its whole output",
            )
        return False

    return wait_for_scheduler(settings, experiment, started, timeout_s=timeout_s, interval_s=0.5)


def _status(client: Any, job_id: str) -> object:
    try:
        return client.get_job_status(job_id)
    except Exception:  # the job server is busy or restarting: ask again
        return "UNKNOWN"


def _log_tail(client: Any, job_id: str) -> str:
    try:
        lines = [line for line in client.get_job_logs(job_id).splitlines() if line.strip()]
    except Exception as exc:
        return f"(its logs could not be read: {_last_line(exc)})"
    errors = [line for line in lines if line.startswith("error:")]
    return (errors or lines or ["no output"])[-1]


def _last_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[-1] if text else type(exc).__name__
