"""Whose policy a snapshot holds: one type for the workers, the store and the database."""

from __future__ import annotations

import enum


class Role(enum.StrEnum):
    """Whose policy a snapshot holds (and whose update a training phase is).

    The workers write snapshots per role and import it through `db.store` (the one part of `db` they
    may import); the database records it (`db.models`). Its own module, so that neither pulls in
    the other's dependencies (the store's torch).
    """

    PROTAGONIST = "protagonist"
    ADVERSARY = "adversary"
