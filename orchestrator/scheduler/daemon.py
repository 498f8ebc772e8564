"""The detached scheduler: a process that outlives the terminal, with its output in a log file."""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
from datetime import datetime
from pathlib import Path

from db.lease import LeaseHeldError, LeaseLostError
from db.models import ExperimentStatus
from db.session import Database
from orchestrator.errors import OrchError
from orchestrator.scheduler.backend import Backend, BackendDeadError
from orchestrator.scheduler.loop import Scheduler
from orchestrator.scheduler.registry import hooks_for
from orchestrator.scheduler.starting import Seen, wait_for_scheduler
from orchestrator.settings import Settings

EXIT_LEASE_HELD = 2
"""exit code of a scheduler that finds another one running the experiment"""
EXIT_LEASE_LOST = 3
"""exit code of a scheduler whose experiment another one took over while it ran"""
START_TIMEOUT_S = 60.0


def log_file_for(settings: Settings, experiment: str) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    settings.log_dir.mkdir(parents=True, exist_ok=True)
    return settings.log_dir / f"{experiment}-{stamp}.log"


UV_HOOK_ENV = "RAY_ENABLE_UV_RUN_RUNTIME_ENV"
"""Ray's switch for propagating a `uv run` environment to workers (off for a detached scheduler)"""


def spawn_detached(settings: Settings, experiment: str, *, train_cpus: int = 1) -> Path:
    """Start a scheduler that outlives this terminal; its output goes to a log file.

    Returns once it holds the experiment (or after START_TIMEOUT_S); raises LeaseHeldError if another
    scheduler has it.
    """
    log_path = log_file_for(settings, experiment)
    env = dict(os.environ, ORCH_DB_URL=settings.db_url, ORCH_STORE_URL=settings.store_url)
    # The scheduler outlives the command that starts it. Ray's `uv run` detection in `ray.init` walks
    # the driver's parent processes and fails (psutil.NoSuchProcess) when a parent exits meanwhile.
    env.setdefault(UV_HOOK_ENV, "0")
    if settings.ray_address:
        env["RAY_ADDRESS"] = settings.ray_address
    with open(log_path, "ab") as out:
        child = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "orchestrator.scheduler",
                experiment,
                "--log-path",
                str(log_path),
                "--train-cpus",
                str(train_cpus),
            ],
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=env,
            cwd=os.getcwd(),
        )
    _wait_until_running(settings, experiment, child, log_path)
    return log_path


def _wait_until_running(
    settings: Settings, experiment: str, child: subprocess.Popen[bytes], log_path: Path
) -> None:
    """Until the new scheduler holds the experiment's lease; its last log line as an error if it exits
    first (exit 2: another scheduler runs the experiment)."""

    def started(seen: Seen) -> bool:
        code = child.poll()
        if code == 0:  # it had nothing to do
            return True
        if code is not None:
            lines = log_path.read_text(errors="replace").strip().splitlines()
            last = lines[-1] if lines else f"exit code {code}"
            if code == EXIT_LEASE_HELD and seen.holder is not None:
                raise LeaseHeldError(experiment, seen.holder.pid, seen.holder.host)
            raise SchedulerStartError(f"the scheduler stopped at once: {last} (log: {log_path})")
        current = seen.holder
        return current is not None and current.pid == child.pid and not current.released

    wait_for_scheduler(settings, experiment, started, timeout_s=START_TIMEOUT_S, interval_s=0.1)


class SchedulerStartError(OrchError):
    """A detached scheduler ended before it took the experiment over."""


def main(argv: list[str] | None = None, *, backend: Backend | None = None) -> int:
    """`python -m orchestrator.scheduler EXP`: run the experiment's scheduler in this process.

    Exit 0 when it finished, 1 when it ended otherwise, EXIT_LEASE_HELD / EXIT_LEASE_LOST as above.
    """
    parser = argparse.ArgumentParser(prog="python -m orchestrator.scheduler")
    parser.add_argument("experiment")
    parser.add_argument("--log-path", default=None)
    parser.add_argument("--train-cpus", type=int, default=1)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stdout)
    settings = Settings.resolve()
    db = Database(settings.db_url)
    try:
        status = Scheduler(
            db,
            settings,
            args.experiment,
            log_path=args.log_path,
            train_cpus=args.train_cpus,
            hooks=hooks_for(db, args.experiment),
            backend=backend,
        ).run()
    except LeaseHeldError as exc:
        print(f"error: {exc}", flush=True)
        return EXIT_LEASE_HELD
    except LeaseLostError as exc:
        print(f"error: {exc}", flush=True)
        return EXIT_LEASE_LOST
    except BackendDeadError as exc:  # the runs went back to pending: `orch resume` continues them
        print(f"error: {exc}", flush=True)
        return 1
    return 0 if status == ExperimentStatus.FINISHED.value else 1
