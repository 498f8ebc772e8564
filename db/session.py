"""Engine set-up and the one session scope every database access goes through."""

from __future__ import annotations

import functools
import logging
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import DBAPIError, IntegrityError, InterfaceError, OperationalError, SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from db.errors import DatabaseError, DatabaseUnavailable, DuplicateError

SQLITE_BUSY_TIMEOUT_MS = 30_000
RETRY_ENV = "ORCH_DB_RETRY_S"
DEFAULT_RETRY_S = 120.0
"""how long `reconnecting` callers wait for a database server that went away"""

log = logging.getLogger("orch.db")
T = TypeVar("T")


def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.close()


def driver_url(url: str) -> str:
    """`url` with the driver this project installs where it names none (``postgresql://`` → psycopg)."""
    for prefix in ("postgresql://", "postgres://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix) :]
    return url


def make_engine(url: str) -> Engine:
    url = driver_url(url)
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        engine = create_engine(
            url, connect_args={"timeout": SQLITE_BUSY_TIMEOUT_MS / 1000, "check_same_thread": False}
        )
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    return create_engine(url, pool_pre_ping=True)


class Database:
    """One results database. ``session()`` is the only way in: it commits, or rolls back and maps errors."""

    def __init__(self, url: str, *, create: bool = True, check: bool = True) -> None:
        """`create`: make an empty database at the newest schema; `check`: refuse one at another revision."""
        self.url = url
        try:
            self.engine = make_engine(url)
        except SQLAlchemyError as exc:
            raise DatabaseError(f"cannot open database {url}: {exc}") from exc
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        if create:
            self.create_schema()
        elif check:
            self.check_schema()

    @contextmanager
    def session(self) -> Iterator[Session]:
        session = self._sessions()
        try:
            yield session
            session.commit()
        except IntegrityError as exc:
            session.rollback()
            raise DuplicateError(_one_line(exc)) from exc
        except (OperationalError, InterfaceError) as exc:
            _rollback_quietly(session)
            error = DatabaseUnavailable if _connection_lost(exc) else DatabaseError
            raise error(f"database {self.url}: {_one_line(exc)}") from exc
        except SQLAlchemyError as exc:
            session.rollback()
            raise DatabaseError(_one_line(exc)) from exc
        except BaseException:
            session.rollback()
            raise
        finally:
            session.close()

    def create_schema(self) -> None:
        """Create an empty database at the newest schema revision; refuse one at an older revision."""
        from db.migrate import ensure_current

        try:
            ensure_current(self.engine, self.url)
        except SQLAlchemyError as exc:
            raise DatabaseError(f"cannot create schema in {self.url}: {_one_line(exc)}") from exc

    def check_schema(self) -> None:
        """Refuse a database at another schema revision than this orch's; create nothing."""
        from db.migrate import check_current

        parsed = make_url(driver_url(self.url))
        if parsed.get_backend_name() == "sqlite" and not _sqlite_file_exists(parsed.database):
            return
        try:
            check_current(self.engine, self.url)
        except SQLAlchemyError:  # unreachable or not a database yet: the first session says so
            return

    def upgrade(self) -> tuple[str | None, str]:
        """Bring the schema to the newest revision: (revision before, revision after)."""
        from db.migrate import upgrade

        try:
            return upgrade(self.engine)
        except SQLAlchemyError as exc:
            raise DatabaseError(f"cannot upgrade {self.url}: {_one_line(exc)}") from exc

    def dispose(self) -> None:
        self.engine.dispose()


def reconnecting(obj: T, patience_s: float | None = None) -> T:
    """`obj`, with each method call retried whole while the database is unavailable (a server restart).

    For objects whose methods are each one idempotent transaction (the scheduler's recorder): a
    call that failed was rolled back, so running it again writes it once. Waits up to `patience_s`
    (default ``ORCH_DB_RETRY_S`` or 120 s), backing off from 0.5 s to 10 s.
    """
    patience = patience_s if patience_s is not None else float(os.environ.get(RETRY_ENV) or DEFAULT_RETRY_S)
    return _Reconnecting(obj, patience)  # type: ignore[return-value]


class _Reconnecting:
    def __init__(self, obj: Any, patience_s: float) -> None:
        self._obj = obj
        self._patience_s = patience_s

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._obj, name)
        if not callable(attr):
            return attr

        @functools.wraps(attr)
        def call(*args: Any, **kwargs: Any) -> Any:
            deadline = time.monotonic() + self._patience_s
            delay = 0.5
            while True:
                try:
                    return attr(*args, **kwargs)
                except DatabaseUnavailable as exc:
                    if time.monotonic() + delay > deadline:
                        raise
                    log.warning("database unavailable (%s); retrying %s in %.1fs", exc, name, delay)
                    time.sleep(delay)
                    delay = min(delay * 2, 10.0)

        return call


def _sqlite_file_exists(database: str | None) -> bool:
    return database is not None and database not in ("", ":memory:") and os.path.exists(database)


def _connection_lost(exc: DBAPIError) -> bool:
    """Whether the server could not be reached or dropped the connection (not a bad statement)."""
    if exc.connection_invalidated or isinstance(exc, InterfaceError):
        return True
    module = type(exc.orig).__module__
    if module.startswith("sqlite3"):
        return "locked" in str(exc.orig) or "busy" in str(exc.orig)
    # psycopg's OperationalError: connection refused, closed or terminated, a serialization failure
    return module.split(".")[0] in ("psycopg", "psycopg2")


def _rollback_quietly(session: Session) -> None:
    try:
        session.rollback()
    except SQLAlchemyError:  # the connection is gone: nothing to roll back
        pass


def _one_line(exc: SQLAlchemyError) -> str:
    orig = getattr(exc, "orig", None)
    return str(orig if orig is not None else exc).splitlines()[0]
