"""The one write API: every transaction that writes to an experiment's rows opens here.

An experiment is run by at most one scheduler, the holder of its lease (`db.lease`). Three kinds of
write exist, and each names itself by the scope it opens:

- `fenced(db, experiment_id, token)`: the lease holder's writes (the scheduler's recorder, and
  through it every hook: the tuner's trial rows and study result included). The transaction's first
  statement confirms the fencing token, so a scheduler whose lease was taken over writes nothing.
- `exclusive(db, experiment)`: a command that rewrites what a scheduler owns (`orch resume`
  putting unfinished runs back in the queue, `orch resume --retrain`, `orch delete`) takes the lease
  itself in the same transaction and gives it back as it commits: it fails with LeaseHeldError while
  a live scheduler runs the experiment, and a scheduler that starts later sees its writes whole.
- `unfenced(db, why)`: the writes that need no lease, each for one of the reasons of `Unfenced`
  (the experiment's first rows, before any scheduler; requests that a running scheduler reads and
  acts on; annotations no scheduler reads or writes).

tests/test_write_path.py holds orch's code to it: no function outside this module writes inside a
bare `Database.session()`.
"""

from __future__ import annotations

import enum
from collections.abc import Iterator
from contextlib import contextmanager

from sqlalchemy.orm import Session

from db import lease
from db.queries import get_experiment
from db.session import Database


class Unfenced(enum.StrEnum):
    """Why a write may go without the lease."""

    TAKING_THE_LEASE = "taking the lease"
    """a scheduler's first transaction: it takes the lease (`db.lease.acquire`, atomic: of two
    schedulers one fails) and marks the runs it will train pending"""
    FIRST_ROWS = "first rows"
    """`orch submit` and `orch tune` recording a new experiment (or study) before any scheduler
    exists; resubmitting a grid adds its new runs pending, a request as below"""
    REQUEST = "request"
    """what a running scheduler picks up and acts on: runs added pending (`orch add`, a resubmitted
    grid's new runs), evaluation requests, stop requests, a cancel (the experiment and its pending
    and running runs marked cancelled: the scheduler stops their jobs), and `orch select` forgetting
    failed evaluations of repaired snapshots so that they are asked again (no scheduler writes a
    failed evaluation again)"""
    ANNOTATION = "annotation"
    """tags and notes: no scheduler reads or writes them"""


@contextmanager
def fenced(db: Database, experiment_id: int, token: int) -> Iterator[Session]:
    """A transaction of the lease holder: refused with LeaseLostError (nothing written) unless
    `token` is still the experiment's fencing token."""
    with db.session() as s:
        lease.confirm(s, experiment_id, token)
        yield s


def confirm(db: Database, experiment_id: int, token: int) -> None:
    """Confirm (and renew) the lease in a transaction of its own: for a write that goes to the
    database through another connection (Optuna's storage), checked just before it."""
    with fenced(db, experiment_id, token):
        pass


@contextmanager
def exclusive(db: Database, experiment: str) -> Iterator[Session]:
    """A transaction under experiment `experiment`'s lease, taken for it alone: LeaseHeldError while
    a live scheduler holds it (NotFoundError: no such experiment); given back as it commits."""
    with db.session() as s:
        experiment_id = get_experiment(s, experiment).id
        token = lease.acquire(s, experiment_id, experiment)
        yield s
        lease.release(s, experiment_id, token)


@contextmanager
def unfenced(db: Database, why: Unfenced) -> Iterator[Session]:
    """A transaction that needs no lease, for the reason `why` (see `Unfenced`)."""
    if not isinstance(why, Unfenced):
        raise TypeError(f"an unfenced write names its reason (an Unfenced), not {why!r}")
    with db.session() as s:
        yield s
