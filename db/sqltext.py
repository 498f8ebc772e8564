"""The text layer of `orch sql`'s read-only checks: a lexer for SQLite's and Postgres's strings and
comments, the statements it splits, and the check that refuses anything but one reading statement.

The connection-level layers (a read-only SQLite URI with an authorizer; a read-only Postgres
transaction) are in `db.readonly`, which runs the query.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Iterator
from dataclasses import dataclass

from db.errors import DatabaseError


class ReadOnlyViolation(DatabaseError):
    """The query tried to write, attach or change settings."""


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
