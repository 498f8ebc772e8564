"""Read-only queries for `orch sql`: the connection itself cannot write, whatever the text says.

Layers, each enough on its own for the common cases, together for the tricky ones:

1. The text: one statement (a `;` may only end it; comments anywhere), starting with a reading keyword
   (SELECT, WITH, VALUES, EXPLAIN; PRAGMA on SQLite; TABLE on Postgres), with no writing keyword
   (INSERT, DELETE, DROP, ...) outside strings and quoted names. The lexer knows each
   dialect's strings and comments (Postgres: E'..' escapes, $tag$ quoting, nested /* */), so a `;`
   hidden from it is hidden from the server too (`db.sqltext`).
2. SQLite: a read-only URI (`mode=ro`), `PRAGMA query_only`, and an authorizer that allows reading
   tables, calling functions other than a few dangerous ones, recursive CTEs, and reading pragmas;
   everything else (writes through `WITH ... DELETE`, TEMP tables, ATTACH - which `VACUUM INTO` uses -,
   pragma assignments, transactions) is denied before it runs.
3. Postgres and others: the session defaults to read-only transactions and the query runs in a
   `READ ONLY` transaction that is rolled back; with psycopg it is sent by the extended protocol, so
   the server itself refuses a second statement; functions that escape the transaction are refused by
   name. For a shared server, also give `orch sql` a role that can only SELECT (`grant_reader`,
   `orch db grant-reader`; docs/queries.md).
"""

from __future__ import annotations

import itertools
import re
import sqlite3
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import SQLAlchemyError

from db.errors import DatabaseError
from db.session import driver_url
from db.sqltext import ReadOnlyViolation as ReadOnlyViolation
from db.sqltext import Token as Token
from db.sqltext import check_query as check_query
from db.sqltext import split_statements as split_statements
from db.sqltext import tokens as tokens


class QueryError(DatabaseError):
    """The database could not run the query (a syntax error, an unknown column, ...)."""

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        super().__init__(message)
        self.hint = hint


Rows = tuple[list[str], list[tuple[Any, ...]]]


# --- running it ------------------------------------------------------------------------------------

DEFAULT_TIMEOUT_S = 60.0
"""how long a query may run (including reading its rows) before it is stopped"""
MAX_VALUE_BYTES = 16 * 2**20
"""the longest string or blob a SQLite query may build (`zeroblob(1e9)` is an error, not 1 GB)"""
_FETCH = 512


class QueryTimeout(QueryError):
    """The query ran past its statement timeout and was stopped."""


def run_readonly_query(
    url: str, query: str, *, max_rows: int | None = None, timeout_s: float = DEFAULT_TIMEOUT_S
) -> Rows:
    """(column names, rows) of one read-only query (at most `max_rows`); ReadOnlyViolation if it
    could write, QueryError if the database cannot run it, QueryTimeout past `timeout_s`."""
    with stream_readonly_query(url, query, timeout_s=timeout_s) as (columns, rows):
        return columns, list(rows if max_rows is None else itertools.islice(rows, max_rows))


@contextmanager
def stream_readonly_query(
    url: str, query: str, *, timeout_s: float = DEFAULT_TIMEOUT_S
) -> Iterator[tuple[list[str], Iterator[tuple[Any, ...]]]]:
    """(column names, rows as they come) of one read-only query; the connection closes on exit.

    The rows are fetched a few hundred at a time, so a caller that writes them out holds no more.
    The timeout covers the whole query, the reading of its rows included; errors while reading
    are raised from the iterator as they are from the call.
    """
    if not timeout_s > 0:
        raise QueryError(f"the timeout must be positive; got {timeout_s}")
    url = driver_url(url)
    parsed = make_url(url)
    dialect = parsed.get_backend_name()
    check_query(query, dialect)
    if dialect == "sqlite":
        with _sqlite_stream(parsed.database or "", query, timeout_s) as streamed:
            yield streamed
    else:
        with _server_stream(url, query, timeout_s) as streamed:
            yield streamed


_READ_ACTIONS = {sqlite3.SQLITE_SELECT, sqlite3.SQLITE_READ, sqlite3.SQLITE_RECURSIVE}
_FORBIDDEN_FUNCTIONS = {"load_extension", "readfile", "writefile", "edit", "fts3_tokenizer"}
_READ_PRAGMAS_WITH_ARGUMENT = {
    "table_info",
    "table_xinfo",
    "index_list",
    "index_info",
    "index_xinfo",
    "foreign_key_list",
    "table_list",
}
"""pragmas whose argument names what to read (a table, an index)"""
_READ_PRAGMAS = _READ_PRAGMAS_WITH_ARGUMENT | {
    "collation_list",
    "compile_options",
    "database_list",
    "function_list",
    "module_list",
    "pragma_list",
    "schema_version",
    "user_version",
    "application_id",
    "encoding",
    "foreign_keys",
    "journal_mode",
    "page_count",
    "page_size",
    "freelist_count",
    "query_only",
}
"""pragmas that only read when called without an argument (`PRAGMA user_version = 3` writes)"""

_SCHEMA_TABLES = {"sqlite_master", "sqlite_temp_master", "sqlite_schema", "sqlite_temp_schema"}
_SCHEMA_COLUMNS = {"type", "name", "tbl_name", "rootpage", "sql"}

_ACTION_NAMES = {
    getattr(sqlite3, name): name.removeprefix("SQLITE_")
    for name in dir(sqlite3)
    if name.startswith("SQLITE_") and name.isupper() and isinstance(getattr(sqlite3, name), int)
}


class _Authorizer:
    """sqlite3 authorizer: allow reading, deny the rest, and remember what was denied first."""

    def __init__(self) -> None:
        self.denied: str | None = None

    def __call__(
        self, action: int, arg1: str | None, arg2: str | None, dbname: str | None, source: str | None
    ) -> int:
        if action in _READ_ACTIONS:
            return sqlite3.SQLITE_OK
        if action == sqlite3.SQLITE_UPDATE and arg1 in _SCHEMA_TABLES and arg2 in _SCHEMA_COLUMNS:
            # SQLite asks this while it loads the schema for a table-valued pragma, e.g.
            # pragma_table_info('runs'); a real UPDATE of the schema is refused by the text check,
            # `query_only` and the read-only file
            return sqlite3.SQLITE_OK
        if action == sqlite3.SQLITE_FUNCTION and (arg2 or "").lower() not in _FORBIDDEN_FUNCTIONS:
            return sqlite3.SQLITE_OK
        if action == sqlite3.SQLITE_PRAGMA:
            name = (arg1 or "").lower()
            if name in _READ_PRAGMAS and (arg2 is None or name in _READ_PRAGMAS_WITH_ARGUMENT):
                return sqlite3.SQLITE_OK
        if self.denied is None:
            what = " ".join(str(a) for a in (arg1, arg2) if a)
            if action == sqlite3.SQLITE_FUNCTION:
                what = f"{arg2}()"
            self.denied = f"{_ACTION_NAMES.get(action, str(action))} {what}".strip()
        return sqlite3.SQLITE_DENY


def _sqlite_stream(
    path: str, query: str, timeout_s: float
) -> AbstractContextManager[tuple[list[str], Iterator[tuple[Any, ...]]]]:
    if not path or path == ":memory:" or not Path(path).exists():
        raise DatabaseError(f"no database at {path or ':memory:'}")
    return _sqlite_connection_stream(path, query, timeout_s)


@contextmanager
def _sqlite_connection_stream(
    path: str, query: str, timeout_s: float
) -> Iterator[tuple[list[str], Iterator[tuple[Any, ...]]]]:
    conn = sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True, timeout=30)
    authorizer = _Authorizer()
    deadline = time.monotonic() + timeout_s
    # SQLite calls this every few thousand VM steps; a non-zero answer interrupts the statement
    conn.set_progress_handler(lambda: int(time.monotonic() > deadline), 10_000)
    conn.setlimit(sqlite3.SQLITE_LIMIT_LENGTH, MAX_VALUE_BYTES)

    def failure(exc: Exception) -> DatabaseError:
        message = str(exc)
        if isinstance(exc, MemoryError):
            return QueryError("query failed: out of memory (its result is too big to hold)")
        if isinstance(exc, sqlite3.ProgrammingError):
            if "one statement" in message:  # more than one statement, by SQLite's own parser
                return ReadOnlyViolation(f"refused: {exc}")
            return QueryError(f"query failed: {message}", hint=_sqlite_tables(path))
        if authorizer.denied is not None or "not authorized" in message or "readonly" in message:
            reason = authorizer.denied or message
            return ReadOnlyViolation(f"refused: orch sql is read-only ({reason})")
        if "interrupted" in message and time.monotonic() > deadline:
            return QueryTimeout(
                f"query stopped after its {timeout_s:g} s timeout", hint="`--timeout S` allows longer"
            )
        if "too big" in message:
            return QueryError(
                f"query failed: {message} (orch sql refuses values over {MAX_VALUE_BYTES // 2**20} MiB)"
            )
        if any(word in message for word in _DATABASE_TROUBLE):
            return DatabaseError(f"database {path}: {message}")
        return QueryError(f"query failed: {message}", hint=_sqlite_tables(path))

    try:
        conn.execute("PRAGMA query_only = ON")
        conn.set_authorizer(authorizer)
        try:
            cur = conn.execute(query)
        except (sqlite3.Error, MemoryError) as exc:
            raise failure(exc) from None
        columns = [d[0] for d in cur.description or ()]

        def rows() -> Iterator[tuple[Any, ...]]:
            while True:
                try:
                    batch = cur.fetchmany(_FETCH)
                except (sqlite3.Error, MemoryError) as exc:
                    raise failure(exc) from None
                if not batch:
                    return
                yield from batch

        yield columns, rows()
    finally:
        conn.close()


_DATABASE_TROUBLE = ("locked", "busy", "disk I/O", "unable to open", "malformed", "not a database")
"""SQLite errors about the database rather than the query (exit 1, not bad input)"""


def _sqlite_tables(path: str) -> str | None:
    """The hint for a query error: the tables and views there are."""
    try:
        conn = sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True, timeout=5)
        try:
            names = [
                str(name)
                for (name,) in conn.execute(
                    "SELECT name FROM sqlite_master WHERE type IN ('table', 'view') "
                    "AND name NOT LIKE 'sqlite_%' ORDER BY type DESC, name"
                )
            ]
        finally:
            conn.close()
    except sqlite3.Error:
        return None
    return _tables_hint(names)


def _tables_hint(names: list[str]) -> str | None:
    return f"tables and views: {', '.join(names)}" if names else None


_REFUSALS = (
    "read-only",
    "read only",
    "permission denied",
    "must be owner",
    "must be superuser",
    "multiple commands",
)
"""what the server says when it refuses a write (a read-only transaction or role, one statement)"""


def _driver_errors() -> tuple[type[Exception], ...]:
    """SQLAlchemy's errors and psycopg's own (raised by its cursor, used directly)."""
    try:
        import psycopg
    except ImportError:
        return (SQLAlchemyError,)
    return (SQLAlchemyError, psycopg.Error)


_DB_ERRORS = _driver_errors()


@contextmanager
def _server_stream(
    url: str, query: str, timeout_s: float
) -> Iterator[tuple[list[str], Iterator[tuple[Any, ...]]]]:
    parsed = make_url(url)
    options = _read_only_connect_args(url, timeout_s)
    engine = create_engine(url, connect_args=options)

    def failure(exc: Exception, conn: Any) -> DatabaseError:
        msg = str(getattr(exc, "orig", exc)).strip().splitlines()[0]
        if any(sign in msg for sign in _REFUSALS):
            return ReadOnlyViolation(f"refused: orch sql is read-only ({msg})")
        if "statement timeout" in msg:
            return QueryTimeout(
                f"query stopped after its {timeout_s:g} s timeout", hint="`--timeout S` allows longer"
            )
        return QueryError(f"query failed: {msg}", hint=_server_tables(conn))

    try:
        with engine.connect() as conn:
            try:
                try:
                    conn.execute(text("SET TRANSACTION READ ONLY"))
                    if parsed.get_backend_name() == "postgresql" and not options:
                        # drivers without libpq options: the timeout for this transaction only
                        conn.execute(text(f"SET LOCAL statement_timeout = {int(timeout_s * 1000)}"))
                    if parsed.get_driver_name() == "psycopg":
                        # the extended protocol: the server itself refuses a second statement
                        driver: Any = conn.connection.driver_connection  # psycopg's, checked above
                        result = driver.cursor()
                        result.execute(query, prepare=True)
                        columns = [d.name for d in result.description or ()]
                    else:
                        # no bound parameters: a ':name' in the query is SQL, not a placeholder
                        result = conn.exec_driver_sql(query)
                        columns = list(result.keys())
                except _DB_ERRORS as exc:
                    raise failure(exc, conn) from None

                def rows() -> Iterator[tuple[Any, ...]]:
                    while True:
                        try:
                            batch = result.fetchmany(_FETCH)
                        except _DB_ERRORS as exc:
                            raise failure(exc, conn) from None
                        if not batch:
                            return
                        yield from (tuple(r) for r in batch)

                yield columns, rows()
            finally:
                conn.rollback()
    finally:
        engine.dispose()


def _server_tables(conn: Any) -> str | None:
    try:
        conn.rollback()
        names = [
            str(name)
            for (name,) in conn.execute(
                text(
                    "SELECT table_name FROM information_schema.tables "
                    "WHERE table_schema = current_schema() ORDER BY table_type, table_name"
                )
            )
        ]
    except Exception:  # the hint is a courtesy: never let it hide the query's own error
        return None
    return _tables_hint(names)


def _read_only_connect_args(url: str, timeout_s: float = DEFAULT_TIMEOUT_S) -> dict[str, Any]:
    """Make every transaction of the session read-only and time-limited, for drivers that take libpq
    options."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "postgresql" and parsed.get_driver_name() in ("psycopg2", "psycopg"):
        # standard_conforming_strings: backslashes in '...' are literal, as the lexer assumes
        return {
            "options": "-c default_transaction_read_only=on -c standard_conforming_strings=on "
            f"-c statement_timeout={int(timeout_s * 1000)}"
        }
    return {}


def grant_reader(url: str, role: str, password: str) -> str:
    """Create (or update) a Postgres role that can only read this database; returns its URL.

    Its transactions default to read-only and it may SELECT every table and view, now and later
    (default privileges of the role that owns them, i.e. the one in `url`).
    """
    url = driver_url(url)
    parsed = make_url(url)
    if parsed.get_backend_name() != "postgresql":
        raise DatabaseError(
            f"a reader role is a PostgreSQL feature, and {parsed.get_backend_name()} has none"
        )
    if not re.fullmatch(r"[a-z_][a-z0-9_]{0,62}", role):
        raise DatabaseError(f"role name {role!r}: use lower-case letters, digits and _")
    engine = create_engine(url, isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as conn:
            database = conn.exec_driver_sql("SELECT current_database()").scalar_one()
            exists = conn.execute(text("SELECT 1 FROM pg_roles WHERE rolname = :r"), {"r": role}).first()
            verb = "ALTER" if exists else "CREATE"
            quoted_password = "'" + password.replace("'", "''") + "'"
            for statement in (
                f"{verb} ROLE {role} LOGIN PASSWORD {quoted_password}",
                f'GRANT CONNECT ON DATABASE "{database}" TO {role}',
                f"GRANT USAGE ON SCHEMA public TO {role}",
                f"GRANT SELECT ON ALL TABLES IN SCHEMA public TO {role}",
                f"ALTER DEFAULT PRIVILEGES IN SCHEMA public GRANT SELECT ON TABLES TO {role}",
                f"ALTER ROLE {role} SET default_transaction_read_only = on",
            ):
                conn.exec_driver_sql(statement)
    except SQLAlchemyError as exc:
        raise DatabaseError(f"cannot create reader role {role}: {exc}") from exc
    finally:
        engine.dispose()
    return parsed.set(username=role, password=password).render_as_string(hide_password=False)
