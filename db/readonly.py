"""Read-only queries for `orch sql`: the connection itself cannot write, whatever the text says.

Layers, each enough on its own for the common cases, together for the tricky ones:

1. The text: one statement (a `;` may only end it; comments anywhere), starting with a reading keyword
   (SELECT, WITH, VALUES, EXPLAIN; PRAGMA on SQLite; TABLE on Postgres), with no writing keyword
   (INSERT, DELETE, DROP, ...) outside strings and quoted names. The lexer knows each
   dialect's strings and comments (Postgres: E'..' escapes, $tag$ quoting, nested /* */), so a `;`
   hidden from it is hidden from the server too.
2. SQLite: a read-only URI (`mode=ro`), `PRAGMA query_only`, and an authorizer that allows reading
   tables, calling functions other than a few dangerous ones, recursive CTEs, and reading pragmas;
   everything else (writes through `WITH ... DELETE`, TEMP tables, ATTACH - which `VACUUM INTO` uses -,
   pragma assignments, transactions) is denied before it runs.
3. Postgres and others: the session defaults to read-only transactions and the query runs in a
   `READ ONLY` transaction that is rolled back; functions that escape the transaction are refused by
   name. For a shared server, also give `orch sql` a role that can only SELECT (docs/queries.md).
"""

from __future__ import annotations

import itertools
import re
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import SQLAlchemyError

from db.errors import DatabaseError


class ReadOnlyViolation(DatabaseError):
    """The query tried to write, attach or change settings."""


class QueryError(DatabaseError):
    """The database could not run the query (a syntax error, an unknown column, ...)."""


Rows = tuple[list[str], list[tuple[Any, ...]]]

READ_KEYWORDS = {
    "sqlite": {"SELECT", "WITH", "VALUES", "EXPLAIN", "PRAGMA"},
    "postgresql": {"SELECT", "WITH", "VALUES", "EXPLAIN", "TABLE"},
}
_DEFAULT_READ_KEYWORDS = {"SELECT", "WITH", "VALUES"}
WRITE_KEYWORDS = {
    "INSERT", "UPDATE", "DELETE", "MERGE", "UPSERT", "TRUNCATE", "DROP", "ALTER", "CREATE", "ATTACH",
    "DETACH", "GRANT", "REVOKE", "VACUUM", "REINDEX",
}  # fmt: skip
"""refused anywhere outside strings and quoted names (e.g. `WITH d AS (DELETE ... RETURNING *)`)"""

# --- the text --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Token:
    kind: str
    """word | punct | string | other"""
    text: str


_QUOTES = {"sqlite": "'\"`[", "postgresql": "'\""}
"""characters that open a string or quoted identifier, per dialect"""
_PG_DOLLAR = re.compile(r"\$([A-Za-z_][A-Za-z0-9_]*)?\$")


def tokens(sql: str, dialect: str) -> Iterator[Token]:
    """The statement-level tokens of `sql` (comments and whitespace dropped, strings kept whole).

    Raises ReadOnlyViolation for an unterminated string, identifier or comment: what the server
    would make of it is not certain.
    """
    postgres = dialect == "postgresql"
    quotes = _QUOTES.get(dialect, "'\"`")
    backslashes = dialect not in _QUOTES  # MySQL and others escape quotes with backslashes
    i, n = 0, len(sql)
    while i < n:
        c = sql[i]
        if c.isspace():
            i += 1
        elif sql.startswith("--", i):
            end = sql.find("\n", i)
            i = n if end < 0 else end + 1
        elif sql.startswith("/*", i):
            i = _block_comment_end(sql, i, nested=postgres)
        elif c in quotes or (postgres and c in "eE" and sql.startswith("'", i + 1)):
            end = _quoted_end(sql, i, backslashes=backslashes or c in "eE")
            yield Token("string", sql[i:end])
            i = end
        elif postgres and c == "$" and (m := _PG_DOLLAR.match(sql, i)):
            close = sql.find(m.group(0), m.end())
            if close < 0:
                raise ReadOnlyViolation("refused: unterminated $-quoted string")
            end = close + len(m.group(0))
            yield Token("string", sql[i:end])
            i = end
        elif c.isalpha() or c == "_":
            j = i + 1
            while j < n and (sql[j].isalnum() or sql[j] in "_$"):
                j += 1
            yield Token("word", sql[i:j])
            i = j
        elif c in ";(),":
            yield Token("punct", c)
            i += 1
        else:
            yield Token("other", c)
            i += 1


def _block_comment_end(sql: str, start: int, *, nested: bool) -> int:
    depth, i = 0, start
    while i < len(sql):
        if sql.startswith("/*", i):
            depth = depth + 1 if nested or depth == 0 else depth
            i += 2
        elif sql.startswith("*/", i):
            depth -= 1
            i += 2
            if depth == 0:
                return i
        else:
            i += 1
    raise ReadOnlyViolation("refused: unterminated /* comment")


def _quoted_end(sql: str, start: int, *, backslashes: bool) -> int:
    """Index after the string or quoted identifier at `start` (a doubled quote is a literal quote)."""
    if sql[start] in "eE":  # Postgres E'...'
        start += 1
    quote = sql[start]
    close = "]" if quote == "[" else quote
    i = start + 1
    while i < len(sql):
        c = sql[i]
        if backslashes and c == "\\":
            i += 2
        elif c == close:
            if close != "]" and sql.startswith(close, i + 1):
                i += 2
            else:
                return i + 1
        else:
            i += 1
    raise ReadOnlyViolation(f"refused: unterminated {quote} quote")


def split_statements(sql: str, dialect: str) -> list[list[Token]]:
    """The non-empty statements of `sql` as token lists."""
    statements: list[list[Token]] = [[]]
    for token in tokens(sql, dialect):
        if token.kind == "punct" and token.text == ";":
            statements.append([])
        else:
            statements[-1].append(token)
    return [s for s in statements if s]


_PG_FORBIDDEN_FUNCTIONS = re.compile(
    r"^(dblink\w*|lo_\w+|pg_terminate_backend|pg_cancel_backend|pg_reload_conf|pg_rotate_logfile"
    r"|set_config|pg_file_\w+|pg_advisory\w*|pg_notify)$",
    re.IGNORECASE,
)


def check_query(sql: str, dialect: str) -> None:
    """Refuse anything but one reading statement (see the module docstring)."""
    statements = split_statements(sql, dialect)
    if not statements:
        raise ReadOnlyViolation("refused: the query is empty")
    if len(statements) > 1:
        second = statements[1][0].text.upper()
        raise ReadOnlyViolation(
            f"refused: orch sql runs one statement, and this has {len(statements)} (the second starts "
            f"with {second}); a ';' may only end the query"
        )
    (statement,) = statements
    first = statement[0]
    allowed = READ_KEYWORDS.get(dialect, _DEFAULT_READ_KEYWORDS)
    if first.kind != "word" or first.text.upper() not in allowed:
        raise ReadOnlyViolation(
            f"refused: orch sql is read-only and runs {', '.join(sorted(allowed))} statements, "
            f"not {first.text.upper()}"
        )
    for token in statement:
        if token.kind == "word" and token.text.upper() in WRITE_KEYWORDS:
            raise ReadOnlyViolation(
                f"refused: orch sql is read-only, and the query contains {token.text.upper()}"
            )
    if dialect == "postgresql":
        for token, following in itertools.pairwise(statement):
            name = token.text.strip('"') if token.kind == "string" and token.text[0] == '"' else token.text
            if (
                following.text == "("
                and token.kind in ("word", "string")
                and _PG_FORBIDDEN_FUNCTIONS.match(name)
            ):
                raise ReadOnlyViolation(f"refused: orch sql does not call {name}()")


# --- running it ------------------------------------------------------------------------------------


def run_readonly_query(url: str, query: str, *, max_rows: int | None = None) -> Rows:
    """(column names, rows) of one read-only query; ReadOnlyViolation if it could write."""
    parsed = make_url(url)
    dialect = parsed.get_backend_name()
    check_query(query, dialect)
    if dialect == "sqlite":
        return _sqlite_query(parsed.database or "", query, max_rows)
    return _server_query(url, query, max_rows)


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


def _sqlite_query(path: str, query: str, max_rows: int | None) -> Rows:
    if not path or path == ":memory:" or not Path(path).exists():
        raise DatabaseError(f"no database at {path or ':memory:'}")
    conn = sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True, timeout=30)
    authorizer = _Authorizer()
    try:
        conn.execute("PRAGMA query_only = ON")
        conn.set_authorizer(authorizer)
        try:
            cur = conn.execute(query)
            columns = [d[0] for d in cur.description or ()]
            rows = cur.fetchmany(max_rows) if max_rows else cur.fetchall()
        except sqlite3.ProgrammingError as exc:  # more than one statement, by SQLite's own parser
            raise ReadOnlyViolation(f"refused: {exc}") from None
        except sqlite3.DatabaseError as exc:
            message = str(exc)
            if authorizer.denied is not None or "not authorized" in message or "readonly" in message:
                reason = authorizer.denied or message
                raise ReadOnlyViolation(f"refused: orch sql is read-only ({reason})") from None
            raise QueryError(f"query failed: {message}") from None
        return columns, [tuple(r) for r in rows]
    finally:
        conn.close()


def _server_query(url: str, query: str, max_rows: int | None) -> Rows:
    engine = create_engine(url, connect_args=_read_only_connect_args(url))
    try:
        with engine.connect() as conn:
            try:
                conn.execute(text("SET TRANSACTION READ ONLY"))
                # no bound parameters: a ':name' in the query is SQL, not a placeholder
                result = conn.exec_driver_sql(query)
                columns = list(result.keys())
                rows = result.fetchmany(max_rows) if max_rows else result.fetchall()
            except SQLAlchemyError as exc:
                msg = str(getattr(exc, "orig", exc)).strip().splitlines()[0]
                if "read-only" in msg or "read only" in msg:
                    raise ReadOnlyViolation(f"refused: orch sql is read-only ({msg})") from None
                raise QueryError(f"query failed: {msg}") from None
            finally:
                conn.rollback()
            return columns, [tuple(r) for r in rows]
    finally:
        engine.dispose()


def _read_only_connect_args(url: str) -> dict[str, Any]:
    """Make every transaction of the session read-only, for drivers that take libpq options."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "postgresql" and parsed.get_driver_name() in ("psycopg2", "psycopg"):
        # standard_conforming_strings: backslashes in '...' are literal, as the lexer assumes
        return {"options": "-c default_transaction_read_only=on -c standard_conforming_strings=on"}
    return {}
