"""Read-only queries for `orch sql`: the connection itself cannot write, whatever the text says."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import SQLAlchemyError

from db.errors import DatabaseError


class ReadOnlyViolation(DatabaseError):
    """The query tried to write, attach or change settings."""


_READ_ACTIONS = {
    sqlite3.SQLITE_SELECT,
    sqlite3.SQLITE_READ,
    sqlite3.SQLITE_FUNCTION,
    sqlite3.SQLITE_RECURSIVE,
}
_READ_PRAGMAS = {"table_info", "table_xinfo", "index_list", "index_info", "foreign_key_list", "table_list"}


def _authorizer(
    action: int, arg1: str | None, arg2: str | None, dbname: str | None, source: str | None
) -> int:
    if action in _READ_ACTIONS:
        return sqlite3.SQLITE_OK
    if action == sqlite3.SQLITE_PRAGMA and arg1 in _READ_PRAGMAS and arg2 is None:
        return sqlite3.SQLITE_OK
    return sqlite3.SQLITE_DENY


def run_readonly_query(
    url: str, query: str, *, max_rows: int | None = None
) -> tuple[list[str], list[tuple[Any, ...]]]:
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        return _sqlite_query(parsed.database or "", query, max_rows)
    return _server_query(url, query, max_rows)


def _sqlite_query(path: str, query: str, max_rows: int | None) -> tuple[list[str], list[tuple[Any, ...]]]:
    if not path or path == ":memory:" or not Path(path).exists():
        raise DatabaseError(f"no database at {path or ':memory:'}")
    conn = sqlite3.connect(f"file:{Path(path).resolve()}?mode=ro", uri=True, timeout=30)
    try:
        conn.execute("PRAGMA query_only = ON")
        conn.set_authorizer(_authorizer)
        try:
            cur = conn.execute(query)
        except sqlite3.ProgrammingError as exc:  # more than one statement
            raise ReadOnlyViolation(f"refused: {exc}") from None
        except sqlite3.DatabaseError as exc:
            if "not authorized" in str(exc) or "readonly" in str(exc):
                raise ReadOnlyViolation(f"refused: orch sql is read-only ({exc})") from None
            raise DatabaseError(f"query failed: {exc}") from None
        columns = [d[0] for d in cur.description or ()]
        rows = cur.fetchmany(max_rows) if max_rows else cur.fetchall()
        return columns, [tuple(r) for r in rows]
    finally:
        conn.close()


def _server_query(url: str, query: str, max_rows: int | None) -> tuple[list[str], list[tuple[Any, ...]]]:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            conn.execute(text("SET TRANSACTION READ ONLY"))
            try:
                result = conn.execute(text(query))
            except SQLAlchemyError as exc:
                msg = str(getattr(exc, "orig", exc)).splitlines()[0]
                if "read-only" in msg or "read only" in msg:
                    raise ReadOnlyViolation(f"refused: orch sql is read-only ({msg})") from None
                raise DatabaseError(f"query failed: {msg}") from None
            columns = list(result.keys())
            rows = result.fetchmany(max_rows) if max_rows else result.fetchall()
            conn.rollback()
            return columns, [tuple(r) for r in rows]
    finally:
        engine.dispose()
