"""Engine set-up and the one session scope every database access goes through."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import IntegrityError, OperationalError, SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from db.errors import DatabaseError, DuplicateError

SQLITE_BUSY_TIMEOUT_MS = 30_000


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

    def __init__(self, url: str, *, create: bool = True) -> None:
        self.url = url
        try:
            self.engine = make_engine(url)
        except SQLAlchemyError as exc:
            raise DatabaseError(f"cannot open database {url}: {exc}") from exc
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        if create:
            self.create_schema()

    @contextmanager
    def session(self) -> Iterator[Session]:
        session = self._sessions()
        try:
            yield session
            session.commit()
        except IntegrityError as exc:
            session.rollback()
            raise DuplicateError(_one_line(exc)) from exc
        except OperationalError as exc:
            session.rollback()
            raise DatabaseError(f"database {self.url}: {_one_line(exc)}") from exc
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

    def upgrade(self) -> tuple[str | None, str]:
        """Bring the schema to the newest revision: (revision before, revision after)."""
        from db.migrate import upgrade

        try:
            return upgrade(self.engine)
        except SQLAlchemyError as exc:
            raise DatabaseError(f"cannot upgrade {self.url}: {_one_line(exc)}") from exc

    def dispose(self) -> None:
        self.engine.dispose()


def _one_line(exc: SQLAlchemyError) -> str:
    orig = getattr(exc, "orig", None)
    return str(orig if orig is not None else exc).splitlines()[0]
