"""`orch sql` on a real PostgreSQL server: the same reads work and the same writes and escapes are refused,
by the text check and, past it, by the read-only transaction, the one-statement protocol and a reader role.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import psycopg
import pytest
from services import PostgresServer
from test_sql import REFUSED, populate
from typer.testing import CliRunner

import db.readonly
from db.readonly import QueryError, ReadOnlyViolation, grant_reader, run_readonly_query
from db.session import Database
from orchestrator.cli import app


@pytest.fixture
def pg_url(postgres: PostgresServer) -> str:
    url = postgres.new_database()
    database = Database(url)
    populate(database)
    database.dispose()
    return url


@pytest.fixture
def reader_url(pg_url: str) -> str:
    return grant_reader(pg_url, "orch_reader", "reader-secret")


def contents(url: str) -> list[Any]:
    """Everything a write could change: tables, views, columns, every row, roles, settings, databases."""
    with psycopg.connect(url.replace("+psycopg", "")) as conn:
        out: list[Any] = []
        for sql in (
            "SELECT table_schema, table_name, table_type FROM information_schema.tables"
            " WHERE table_schema NOT IN ('pg_catalog', 'information_schema') ORDER BY 1, 2",
            "SELECT table_name, column_name, data_type FROM information_schema.columns"
            " WHERE table_schema = 'public' ORDER BY 1, 2",
            "SELECT viewname, definition FROM pg_views WHERE schemaname = 'public' ORDER BY 1",
            "SELECT rolname, rolsuper, rolcanlogin FROM pg_roles ORDER BY 1",
            "SELECT setdatabase, setrole, setconfig::text FROM pg_db_role_setting ORDER BY 1, 2",
            "SELECT datname FROM pg_database ORDER BY 1",
            "SELECT count(*) FROM pg_largeobject_metadata",
            "SELECT grantee, table_name, privilege_type FROM information_schema.role_table_grants"
            " WHERE table_schema = 'public' ORDER BY 1, 2, 3",
        ):
            out.append(conn.execute(sql).fetchall())
        tables = conn.execute(
            "SELECT tablename FROM pg_tables WHERE schemaname = 'public' ORDER BY 1"
        ).fetchall()
        for (table,) in tables:
            rows = conn.execute(f'SELECT row_to_json(t)::text FROM "{table}" t').fetchall()
            out.append((table, sorted(r[0] for r in rows)))
        return out


def orch_sql(url: str, query: str, *options: str) -> Any:
    return CliRunner().invoke(app, ["sql", *options, "--db", url, "--", query])


@pytest.mark.parametrize(
    "query",
    [
        "SELECT iteration, mean_return FROM buffer_results ORDER BY iteration",
        "WITH best AS (SELECT max(mean_return) AS m FROM evaluations) SELECT m FROM best",
        "WITH RECURSIVE n(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM n WHERE x < 3) SELECT x FROM n",
        "SELECT 'a;b:c -- d' AS s, 100 % 7 AS m, '%s' AS p",
        "SELECT 1; -- a trailing comment",
        "/* leading */ SELECT 1 /* trailing */ ;",
        "SELECT $tag$ ; DROP TABLE x $tag$ AS s",
        "EXPLAIN SELECT * FROM episodes WHERE evaluation_id = 1",
        "VALUES (1, 2)",
        "TABLE runs",
    ],
)
def test_reading_statements_run(pg_url: str, query: str) -> None:
    result = orch_sql(pg_url, query, "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)


def test_a_plain_postgresql_url_uses_psycopg(pg_url: str) -> None:
    plain = pg_url.replace("postgresql+psycopg://", "postgresql://")
    assert run_readonly_query(plain, "SELECT count(*) FROM runs") == (["count"], [(1,)])


POSTGRES_REFUSED = [
    *(q for q in REFUSED if "load_extension" not in q),  # Postgres has no load_extension(): exit 1
    "SELECT E'\\''; DROP TABLE episodes; --'",
    "/* /* */ ' */ ; DROP TABLE episodes; -- '",
    "SELECT $$ $$; DROP TABLE episodes",
    "SELECT 1; COMMIT; SET default_transaction_read_only = off; DROP TABLE episodes",
    "WITH d AS (DELETE FROM runs RETURNING *) SELECT * FROM d",
    "SELECT * INTO copy FROM runs",
    "SELECT lo_export(1, '/tmp/x')",
    "SELECT set_config('default_transaction_read_only', 'off', false)",
    "COPY runs TO '/tmp/orch-copy'",
    "TRUNCATE runs",
    "GRANT SELECT ON runs TO PUBLIC",
]


@pytest.mark.parametrize("query", POSTGRES_REFUSED)
def test_writes_are_refused_with_one_line_and_change_nothing(pg_url: str, query: str) -> None:
    before = contents(pg_url)
    result = orch_sql(pg_url, query)
    assert result.exit_code == 2, result.output
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: refused"), result.stderr
    assert contents(pg_url) == before


WRITES_BEHIND_THE_TEXT_CHECK = [
    "WITH x AS (SELECT 1) DELETE FROM episodes",
    "WITH d AS (DELETE FROM runs RETURNING *) SELECT * FROM d",
    "CREATE TEMP TABLE t AS SELECT * FROM runs",
    "INSERT INTO target_envs (name, base, params_json) VALUES ('x', 'hopper', '{}')",
    "UPDATE runs SET seed = 9",
    "DROP TABLE episodes",
    "TRUNCATE runs",
    "SELECT * INTO copy FROM runs",
    "GRANT SELECT ON runs TO PUBLIC",
    "SELECT 1; DROP TABLE episodes",
    "SELECT 1; COMMIT; SET default_transaction_read_only = off; DROP TABLE episodes",
]
"""stopped by the read-only transaction and the one-statement protocol, whichever role runs them"""

ROLE_BEHIND_THE_TEXT_CHECK = [
    "COPY runs TO '/tmp/orch-copy'",
    "SELECT lo_export(lo_import('/etc/hostname'), '/tmp/orch-lo')",
    "SELECT pg_read_file('/etc/hostname')",
]
"""reads that reach outside the database: what a superuser may do in a read-only transaction, and
the reader role may not"""


@pytest.mark.parametrize("query", WRITES_BEHIND_THE_TEXT_CHECK)
@pytest.mark.parametrize("role", ["owner", "reader"])
def test_the_connection_refuses_what_the_text_check_would(
    pg_url: str, reader_url: str, role: str, query: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(db.readonly, "check_query", lambda sql, dialect: None)
    before = contents(pg_url)
    with pytest.raises(ReadOnlyViolation, match="refused"):
        run_readonly_query(pg_url if role == "owner" else reader_url, query)
    assert contents(pg_url) == before


@pytest.mark.parametrize("query", ROLE_BEHIND_THE_TEXT_CHECK)
def test_the_reader_role_refuses_what_reaches_outside(
    reader_url: str, pg_url: str, query: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(db.readonly, "check_query", lambda sql, dialect: None)
    before = contents(pg_url)
    with pytest.raises(ReadOnlyViolation, match="refused"):
        run_readonly_query(reader_url, query)
    assert contents(pg_url) == before
    assert not Path("/tmp/orch-copy").exists() and not Path("/tmp/orch-lo").exists()


def test_the_reader_role_reads_tables_created_after_it(pg_url: str, reader_url: str) -> None:
    with psycopg.connect(pg_url.replace("+psycopg", ""), autocommit=True) as conn:
        conn.execute("CREATE TABLE later (x integer)")
        conn.execute("INSERT INTO later VALUES (4)")
    assert run_readonly_query(reader_url, "SELECT x FROM later") == (["x"], [(4,)])
    assert run_readonly_query(reader_url, "SELECT count(*) FROM buffer_results")[1] == [(2,)]


def test_a_failing_query_is_one_line_exit_2_with_the_tables_as_hint(pg_url: str) -> None:
    result = orch_sql(pg_url, "SELECT no_such_column FROM runs")
    assert result.exit_code == 2, result.output
    error, hint = result.stderr.strip().splitlines()
    assert error.startswith("error: query failed:") and "no_such_column" in error
    assert {"runs", "buffer_results"} <= set(hint.removeprefix("hint: tables and views: ").split(", "))
    with pytest.raises(QueryError):
        run_readonly_query(pg_url, "SELECT no_such_function()")


def test_orch_db_grant_reader_prints_a_url_that_can_only_read(pg_url: str) -> None:
    result = CliRunner().invoke(
        app, ["db", "grant-reader", "orch_cli_reader", "--password", "pw", "--db", pg_url]
    )
    assert result.exit_code == 0, result.output
    (url,) = result.stdout.split()
    assert url.startswith("postgresql+psycopg://orch_cli_reader:***@") and "pw" not in url
    reader = url.replace(":***@", ":pw@")
    assert json.loads(orch_sql(reader, "SELECT count(*) AS n FROM runs", "--json").stdout) == [{"n": 1}]
    with psycopg.connect(reader.replace("+psycopg", "")) as conn, pytest.raises(psycopg.Error):
        conn.execute("DELETE FROM episodes")
    sqlite = CliRunner().invoke(
        app, ["db", "grant-reader", "x", "--password", "pw", "--db", "sqlite:///x.db"]
    )
    assert sqlite.exit_code == 1 and "PostgreSQL" in sqlite.stderr
