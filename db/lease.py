"""Which scheduler runs an experiment: a lease in the database, taken atomically, renewed by heartbeats.

One row per experiment (`experiment_leases`) holds the owner (host, pid) and a fencing token that goes up
by one at every take-over. A scheduler writes only in transactions that first confirm its token
(`confirm`), so once another scheduler has taken the lease the old one's writes are refused, and the two
can never interleave rows. On the scheduler's own host a lease is held while its process lives; from
another host, until it expires (`LEASE_TTL_S` after the last renewal).
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass
from datetime import datetime
from typing import TYPE_CHECKING, Any, cast

from sqlalchemy import select, update
from sqlalchemy.orm import Session

if TYPE_CHECKING:
    from sqlalchemy.engine import CursorResult

from db.errors import DatabaseError
from db.models import ExperimentLease, utcnow

HEARTBEAT_EVERY_S = 2.0
"""how often a scheduler renews its lease (and its heartbeat)"""
LEASE_TTL_S = 2 * HEARTBEAT_EVERY_S
"""a lease not renewed for this long has expired (seen from another host: the scheduler is dead)"""


class LeaseHeldError(DatabaseError):
    """Another live scheduler holds the experiment."""

    def __init__(self, experiment: str, pid: int, host: str) -> None:
        super().__init__(f"experiment {experiment} is being run by pid {pid} on {host}")
        self.experiment, self.pid, self.host = experiment, pid, host


class LeaseLostError(DatabaseError):
    """This scheduler's lease was taken over: it must stop without writing."""


@dataclass(frozen=True)
class Holder:
    pid: int
    host: str
    token: int
    process_start: str | None
    renewed_at: datetime
    released: bool

    def alive(self, now: datetime | None = None) -> bool:
        """Whether the holder still runs: its process on this host, else an unexpired lease."""
        if self.released:
            return False
        if self.host == socket.gethostname():
            return process_alive(self.pid, self.process_start)
        return ((now or utcnow()) - self.renewed_at).total_seconds() < LEASE_TTL_S


def holder(session: Session, experiment_id: int) -> Holder | None:
    row = session.get(ExperimentLease, experiment_id)
    if row is None:
        return None
    return Holder(
        row.pid, row.host, row.token, row.process_start, row.renewed_at, row.released_at is not None
    )


def acquire(session: Session, experiment_id: int, experiment: str) -> int:
    """Take the lease for this process; its fencing token. Raises LeaseHeldError if a live scheduler has it.

    Atomic: a first lease is an insert of the one row (a second insert fails), a take-over an update
    conditioned on the token read (a second one matches no row). Either way the loser gets an error
    from the database or no row; call again and it sees the winner.
    """
    now = utcnow()
    current = holder(session, experiment_id)
    me = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "process_start": process_start(os.getpid()),
        "renewed_at": now,
        "released_at": None,
    }
    if current is None:
        session.add(ExperimentLease(experiment_id=experiment_id, token=1, **me))
        session.flush()
        return 1
    if current.alive(now):
        raise LeaseHeldError(experiment, current.pid, current.host)
    token = current.token + 1
    taken = cast(  # an UPDATE's result: it has a rowcount
        "CursorResult[Any]",
        session.execute(
            update(ExperimentLease)
            .where(ExperimentLease.experiment_id == experiment_id, ExperimentLease.token == current.token)
            .values(token=token, **me)
            .execution_options(synchronize_session=False)
        ),
    )
    if taken.rowcount != 1:
        raise LeaseHeldError(experiment, current.pid, current.host)
    return token


def confirm(session: Session, experiment_id: int, token: int) -> None:
    """Renew the lease as the transaction's first write; raises LeaseLostError if it is not ours."""
    renewed = cast(  # an UPDATE's result: it has a rowcount
        "CursorResult[Any]",
        session.execute(
            update(ExperimentLease)
            .where(
                ExperimentLease.experiment_id == experiment_id,
                ExperimentLease.token == token,
                ExperimentLease.released_at.is_(None),
            )
            .values(renewed_at=utcnow())
            .execution_options(synchronize_session=False)
        ),
    )
    if renewed.rowcount != 1:
        now = session.scalar(select(ExperimentLease).where(ExperimentLease.experiment_id == experiment_id))
        by = f" by pid {now.pid} on {now.host}" if now is not None and now.token != token else ""
        raise LeaseLostError(f"this scheduler's lease of the experiment was taken over{by}")


def release(session: Session, experiment_id: int, token: int) -> None:
    session.execute(
        update(ExperimentLease)
        .where(ExperimentLease.experiment_id == experiment_id, ExperimentLease.token == token)
        .values(released_at=utcnow())
        .execution_options(synchronize_session=False)
    )


def process_start(pid: int) -> str | None:
    """When the process started (clock ticks since boot, from /proc): with the pid, it names the process."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def process_alive(pid: int, started: str | None = None) -> bool:
    """Whether process `pid` runs on this host (a zombie does not), and is the one started at `started`."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    except OverflowError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return True
    if fields[0] == "Z":
        return False
    return started is None or fields[19] == started
