"""The detached scheduler: a process that outlives the terminal, with its output in a log file."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from datetime import datetime
from pathlib import Path

from db.models import ExperimentStatus
from db.session import Database
from orchestrator.settings import Settings


def log_file_for(settings: Settings, experiment: str) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    settings.log_dir.mkdir(parents=True, exist_ok=True)
    return settings.log_dir / f"{experiment}-{stamp}.log"


def spawn_detached(settings: Settings, experiment: str, *, train_cpus: int = 1) -> Path:
    """Start a scheduler that outlives this terminal; its output goes to a log file."""
    import subprocess

    log_path = log_file_for(settings, experiment)
    env = dict(os.environ, ORCH_DB_URL=settings.db_url, ORCH_STORE_URL=settings.store_url)
    if settings.ray_address:
        env["RAY_ADDRESS"] = settings.ray_address
    with open(log_path, "ab") as out:
        subprocess.Popen(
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
    return log_path


def main(argv: list[str] | None = None) -> int:
    """`python -m orchestrator.scheduler EXP`: run the experiment's scheduler in this process."""
    from orchestrator.scheduler.loop import Scheduler

    parser = argparse.ArgumentParser(prog="python -m orchestrator.scheduler")
    parser.add_argument("experiment")
    parser.add_argument("--log-path", default=None)
    parser.add_argument("--train-cpus", type=int, default=1)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stdout)
    settings = Settings.resolve()
    db = Database(settings.db_url)
    status = Scheduler(
        db, settings, args.experiment, log_path=args.log_path, train_cpus=args.train_cpus
    ).run()
    return 0 if status == ExperimentStatus.FINISHED.value else 1
