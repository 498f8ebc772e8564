"""Waiting for a scheduler just started (a detached process, a Ray job) to take its experiment over."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from db.lease import Holder, holder
from db.queries import SchedulerInfo, get_experiment, latest_scheduler
from db.session import Database
from orchestrator.settings import Settings


@dataclass(frozen=True)
class Seen:
    """What the database shows of the experiment's schedulers at one look."""

    holder: Holder | None
    """the experiment's lease"""
    latest: SchedulerInfo | None
    """the newest scheduler process recorded for it"""


def wait_for_scheduler(
    settings: Settings,
    experiment: str,
    started: Callable[[Seen], bool],
    *,
    timeout_s: float,
    interval_s: float,
) -> bool:
    """Look at the experiment's lease and newest scheduler every `interval_s` and ask `started`, which
    raises where the scheduler ended without the experiment: True once it answers True, False when
    `timeout_s` passed first. Reads only."""
    db = Database(settings.db_url, create=False)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with db.session() as s:
                exp_id = get_experiment(s, experiment).id
                seen = Seen(holder(s, exp_id), latest_scheduler(s, exp_id))
            if started(seen):
                return True
            time.sleep(interval_s)
        return False
    finally:
        db.dispose()
