"""`orch sql`: reads work, and every way of writing is refused with one line, exit code 2, no change."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import sqlite3
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

import db.readonly
from db.models import Episode, Evaluation, Experiment, Role, Run, Snapshot, TargetEnv
from db.readonly import ReadOnlyViolation, check_query, run_readonly_query, split_statements
from db.session import Database
from orchestrator.cli import app


@pytest.fixture
def db_path(tmp_path: Path) -> Path:
    path = tmp_path / "data" / "orch.db"
    path.parent.mkdir()
    database = Database(f"sqlite:///{path}")
    populate(database)
    database.dispose()
    return path


def populate(database: Database) -> None:
    """Two snapshots of one run, each evaluated with two episodes."""
    with database.session() as s:
        exp = Experiment(name="exp", spec_yaml="", source="hopper", evaluate_json="{}")
        s.add(exp)
        s.flush()
        run = Run(
            experiment_id=exp.id, key="k", algorithm="ppo", clip=0.2, seed=0, config_json="{}",
            total_iterations=2, total_timesteps=100,
        )  # fmt: skip
        target = TargetEnv(name="hopper", base="hopper", params_json="{}")
        s.add_all([run, target])
        s.flush()
        for iteration in (1, 2):
            snap = Snapshot(
                run_id=run.id, role=Role.PROTAGONIST, iteration=iteration, timesteps=50 * iteration,
                uri=f"file://x/{iteration}", sha256="0" * 64, bytes=1,
            )  # fmt: skip
            s.add(snap)
            s.flush()
            ev = Evaluation(
                snapshot_id=snap.id, target_env_id=target.id, episodes=2, mean_return=10.0 * iteration,
                std_return=1.0, mean_length=5.0,
            )  # fmt: skip
            s.add(ev)
            s.flush()
            s.add_all(
                [Episode(evaluation_id=ev.id, seed=i, episode=0, return_=9.0 + i, length=5) for i in (0, 1)]
            )


def test_contents_sees_a_write(db_path: Path) -> None:
    before = contents(db_path)
    conn = sqlite3.connect(db_path)
    conn.execute("PRAGMA user_version = 3")
    conn.close()
    assert contents(db_path) != before


def contents(path: Path) -> tuple[list[str], list[str], int, str]:
    """Every file next to the database, its dump (schema and rows), user_version and file hash."""
    conn = sqlite3.connect(f"{path.as_uri()}?mode=ro", uri=True)
    try:
        dump = list(conn.iterdump())
        (user_version,) = conn.execute("PRAGMA user_version").fetchone()
    finally:
        conn.close()
    files = sorted(p.name for p in path.parent.iterdir() if not p.name.endswith(("-wal", "-shm")))
    return files, dump, user_version, hashlib.sha256(path.read_bytes()).hexdigest()


def orch_sql(path: Path, query: str, *options: str) -> Any:
    return CliRunner().invoke(app, ["sql", *options, "--db", f"sqlite:///{path}", "--", query])


# --- reading ---------------------------------------------------------------------------------------


def test_select_prints_a_table(db_path: Path) -> None:
    result = orch_sql(db_path, "SELECT iteration, mean_return FROM buffer_results ORDER BY iteration")
    assert result.exit_code == 0, result.output
    assert "iteration" in result.stdout and "20" in result.stdout and "2 rows" in result.stdout


def test_json_and_csv(db_path: Path) -> None:
    query = "SELECT seed, return FROM episodes ORDER BY evaluation_id, seed LIMIT 2"
    as_json = orch_sql(db_path, query, "--json")
    assert as_json.exit_code == 0, as_json.output
    assert json.loads(as_json.stdout) == [{"seed": 0, "return": 9.0}, {"seed": 1, "return": 10.0}]
    as_csv = orch_sql(db_path, query, "--csv")
    assert list(csv.reader(io.StringIO(as_csv.stdout))) == [["seed", "return"], ["0", "9.0"], ["1", "10.0"]]


@pytest.mark.parametrize(
    "query",
    [
        "WITH best AS (SELECT max(mean_return) AS m FROM evaluations) SELECT m FROM best",
        "WITH RECURSIVE n(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM n WHERE x < 3) SELECT x FROM n",
        "SELECT 'a;b:c -- d' AS s",
        "SELECT 1; -- a trailing comment",
        "/* leading */ SELECT 1 /* trailing */ ;",
        "PRAGMA table_info(runs)",
        "SELECT name FROM pragma_table_info('runs')",
        "EXPLAIN QUERY PLAN SELECT * FROM episodes WHERE evaluation_id = 1",
        "VALUES (1, 2)",
    ],
)
def test_reading_statements_run(db_path: Path, query: str) -> None:
    result = orch_sql(db_path, query, "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)


def test_reads_while_a_writer_holds_a_transaction(db_path: Path) -> None:
    writer = sqlite3.connect(db_path)
    try:
        writer.execute("BEGIN IMMEDIATE")
        writer.execute("UPDATE runs SET attempts = 5")
        _, rows = run_readonly_query(f"sqlite:///{db_path}", "SELECT attempts FROM runs")
        assert rows == [(0,)]
    finally:
        writer.rollback()
        writer.close()


# --- refusing --------------------------------------------------------------------------------------

REFUSED = [
    "INSERT INTO target_envs (name, base, params_json) VALUES ('x', 'hopper', '{}')",
    "REPLACE INTO target_envs (id, name, base, params_json) VALUES (1, 'x', 'hopper', '{}')",
    "UPDATE runs SET status = 'failed'",
    "DELETE FROM episodes",
    "DROP TABLE episodes",
    "DROP VIEW buffer_results",
    "ALTER TABLE runs ADD COLUMN x INTEGER",
    "CREATE TABLE t (x INTEGER)",
    "CREATE TEMP TABLE t AS SELECT * FROM runs",
    "CREATE INDEX ix ON episodes (length)",
    "ATTACH DATABASE 'other.db' AS other",
    "ATTACH 'file:other.db?mode=rwc' AS other",
    "DETACH other",
    "PRAGMA user_version = 7",
    "PRAGMA journal_mode = DELETE",
    "PRAGMA query_only = OFF",
    "PRAGMA writable_schema = ON",
    "VACUUM",
    "VACUUM INTO 'copy.db'",
    "REINDEX",
    "ANALYZE",
    "BEGIN",
    "SELECT load_extension('/tmp/evil')",
    "SELECT 1; DROP TABLE episodes",
    "SELECT 1; DROP TABLE episodes; -- trailing comment",
    "SELECT 1 /* ; */; DELETE FROM runs",
    "SELECT ';'; DELETE FROM runs --';",
    "SELECT 1;\nDELETE FROM runs",
    "WITH x AS (SELECT 1) DELETE FROM episodes",
    "WITH x AS (SELECT 1) INSERT INTO target_envs (name, base, params_json) SELECT 'x', 'h', '{}' FROM x",
    "WITH x AS (SELECT 1) UPDATE runs SET seed = 9",
    "EXPLAIN DELETE FROM episodes",
    "-- a comment first\nDELETE FROM episodes",
    "SELECT 1 /* unterminated",
    "",
]


@pytest.mark.parametrize("query", REFUSED)
def test_writes_are_refused_with_one_line_and_change_nothing(
    db_path: Path, query: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(db_path.parent)  # where relative file names (copy.db, other.db) would land
    before = contents(db_path)
    result = orch_sql(db_path, query)
    assert result.exit_code == 2, result.output
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: refused"), result.stderr
    assert contents(db_path) == before


# What the text check lets through must still be stopped by the connection: run past it.
BEHIND_THE_TEXT_CHECK = [
    "WITH x AS (SELECT 1) DELETE FROM episodes",
    "CREATE TEMP TABLE t AS SELECT * FROM runs",
    "VACUUM INTO 'copy.db'",
    "ATTACH DATABASE 'other.db' AS other",
    "PRAGMA user_version = 7",
    "PRAGMA query_only = OFF",
    "SELECT load_extension('/tmp/evil')",
    "INSERT INTO target_envs (name, base, params_json) VALUES ('x', 'hopper', '{}')",
    "DROP TABLE episodes",
    "BEGIN",
    "SELECT 1; DROP TABLE episodes",
]


@pytest.mark.parametrize("query", BEHIND_THE_TEXT_CHECK)
def test_the_connection_refuses_what_the_text_check_would(
    db_path: Path, query: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(db_path.parent)  # where relative file names (copy.db, other.db) would land
    monkeypatch.setattr(db.readonly, "check_query", lambda sql, dialect: None)
    before = contents(db_path)
    with pytest.raises(ReadOnlyViolation, match="refused"):
        run_readonly_query(f"sqlite:///{db_path}", query)
    assert contents(db_path) == before


@pytest.mark.parametrize(
    ("query", "message"),
    [
        ("SELECT no_such_column FROM runs", "no such column: no_such_column"),
        ("SELECT * FROM no_such_table", "no such table: no_such_table"),
        ("SELECT ?", "Incorrect number of bindings"),
        ("SELECT FROM", "syntax error"),
    ],
)
def test_a_failing_query_is_one_line_exit_2_with_the_tables_as_hint(
    db_path: Path, query: str, message: str
) -> None:
    result = orch_sql(db_path, query)
    assert result.exit_code == 2, result.output
    error, hint = result.stderr.strip().splitlines()
    assert error.startswith("error: query failed: ") and message in error
    assert hint.startswith("hint: tables and views: ")
    assert {"runs", "evaluations", "episodes", "buffer_results"} <= set(hint.split(": ", 2)[2].split(", "))


def test_no_database(tmp_path: Path) -> None:
    result = orch_sql(tmp_path / "missing.db", "SELECT 1")
    assert result.exit_code == 2 and f"no database at sqlite:///{tmp_path / 'missing.db'}" in result.stderr
    assert not (tmp_path / "missing.db").exists()


# --- the text check on its own, and the Postgres path -------------------------------------------


@pytest.mark.parametrize(
    ("query", "statements"),
    [
        ("SELECT 1", 1),
        ("SELECT 1;", 1),
        ("SELECT 1; -- x; y", 1),
        ("SELECT ';'", 1),
        ('SELECT ";"', 1),
        ("SELECT [a;b] FROM t", 1),
        ("SELECT `a;b` FROM t", 1),
        ("SELECT 'it''s; fine'", 1),
        ("SELECT 1; SELECT 2", 2),
        ("SELECT '\\'; SELECT 2", 2),  # no backslash escapes in SQLite strings
    ],
)
def test_sqlite_statement_splitting(query: str, statements: int) -> None:
    assert len(split_statements(query, "sqlite")) == statements


@pytest.mark.parametrize(
    "query",
    [
        "SELECT E'\\''; DROP TABLE x; --'",  # E'\'' is one quote: the DROP is outside the string
        "SELECT '\\'; DROP TABLE x; --'",  # standard strings: the backslash is literal
        "/* /* */ ' */ ; DROP TABLE x; -- '",  # Postgres nests comments: the quote is commented out
        "SELECT $$ $$; DROP TABLE x",
        "SELECT 1; COMMIT; SET default_transaction_read_only = off; DROP TABLE x",
        "WITH d AS (DELETE FROM runs RETURNING *) SELECT * FROM d",
        "SELECT * INTO copy FROM runs; SELECT 1",
        "SELECT dblink_exec('dbname=orch', 'DROP TABLE runs')",
        "SELECT public.dblink_exec('x', 'y')",
        "SELECT \"dblink_exec\"('x', 'y')",
        "SELECT lo_export(1, '/tmp/x')",
        "SELECT set_config('default_transaction_read_only', 'off', false)",
        "SELECT pg_terminate_backend(1)",
        "PRAGMA table_info(runs)",
        "COPY runs TO '/tmp/x'",
        "TRUNCATE runs",
    ],
)
def test_postgres_tricks_are_refused_by_the_text_check(query: str) -> None:
    with pytest.raises(ReadOnlyViolation, match="refused"):
        check_query(query, "postgresql")


@pytest.mark.parametrize(
    "query",
    [
        "SELECT $tag$ ; DROP TABLE x $tag$",
        "SELECT E'a\\'; b'",
        "SELECT 1 /* /* nested */ ; still a comment */",
        "TABLE runs",
        "SELECT arr[1] FROM t",
        "SELECT '12:30' AS t, 100 % 7 AS m",
    ],
)
def test_postgres_reads_pass_the_text_check(query: str) -> None:
    check_query(query, "postgresql")


class FakeConnection:
    def __init__(self, log: list[str]) -> None:
        self.log = log

    def __enter__(self) -> FakeConnection:
        return self

    def __exit__(self, *exc: object) -> None:
        self.log.append("close")

    def execute(self, statement: Any) -> None:
        self.log.append(str(statement))

    def exec_driver_sql(self, sql: str) -> Any:
        self.log.append(sql)

        class Result:
            def keys(self) -> list[str]:
                return ["x"]

            def __init__(self) -> None:
                self.rows = [(1,)]

            def fetchmany(self, size: int) -> list[tuple[int]]:
                batch, self.rows = self.rows[:size], self.rows[size:]
                return batch

        return Result()

    def rollback(self) -> None:
        self.log.append("rollback")


class FakeEngine:
    def __init__(self, log: list[str]) -> None:
        self.log = log

    def connect(self) -> FakeConnection:
        return FakeConnection(self.log)

    def dispose(self) -> None:
        self.log.append("dispose")


def test_postgres_runs_in_a_read_only_transaction_that_is_rolled_back(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    log: list[str] = []
    engines: list[dict[str, Any]] = []

    def fake_create_engine(url: str, **kwargs: Any) -> FakeEngine:
        engines.append(kwargs)
        return FakeEngine(log)

    monkeypatch.setattr(db.readonly, "create_engine", fake_create_engine)
    url = "postgresql+psycopg2://orch@db/orch"
    assert run_readonly_query(url, "SELECT 1 AS x") == (["x"], [(1,)])
    assert log == ["SET TRANSACTION READ ONLY", "SELECT 1 AS x", "rollback", "close", "dispose"]
    assert "default_transaction_read_only=on" in engines[0]["connect_args"]["options"]

    with pytest.raises(ReadOnlyViolation):
        run_readonly_query(url, "SELECT 1; DROP TABLE runs")
    assert len(engines) == 1, "a refused query never connects"


# --- what a query may cost ------------------------------------------------------------------------

INFINITE = "WITH RECURSIVE n(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM n) SELECT x FROM n"


@pytest.mark.parametrize("options", [(), ("--csv",), ("--json",)])
def test_an_infinite_recursive_query_is_stopped_by_the_timeout(
    db_path: Path, options: tuple[str, ...]
) -> None:
    result = orch_sql(db_path, INFINITE, "--timeout", "0.5", *options)
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().splitlines() == [
        "error: query stopped after its 0.5 s timeout",
        "hint: `--timeout S` allows longer",
    ]


def test_a_query_that_needs_no_reading_is_stopped_too(db_path: Path) -> None:
    query = "WITH RECURSIVE n(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM n) SELECT count(*) FROM n"
    with pytest.raises(db.readonly.QueryTimeout):
        run_readonly_query(f"sqlite:///{db_path}", query, timeout_s=0.3)


def test_the_default_timeout_is_a_minute() -> None:
    assert db.readonly.DEFAULT_TIMEOUT_S == 60.0


@pytest.mark.parametrize("query", ["SELECT zeroblob(1e9)", "SELECT length(randomblob(2e9))"])
def test_memory_bombs_end_in_one_line(db_path: Path, query: str) -> None:
    result = orch_sql(db_path, query)
    assert result.exit_code == 2, result.output
    (line,) = result.stderr.strip().splitlines()[:1]
    assert "too big" in line and "MiB" in line
    assert "Traceback" not in result.output


def test_the_table_shows_a_capped_number_of_rows_and_says_how_many_it_left_out(db_path: Path) -> None:
    query = "WITH RECURSIVE n(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM n WHERE x < 2500) SELECT x FROM n"
    result = orch_sql(db_path, query)
    assert result.exit_code == 0, result.output
    shown = [line.strip() for line in result.stdout.splitlines()]
    assert "1000" in shown and "1001" not in shown
    assert "1000 of 2500 rows shown (1500 not shown); --csv or --json prints them all" in result.stdout
    fewer = orch_sql(db_path, query, "--max-rows", "10")
    assert "10 of 2500 rows shown" in fewer.stdout


@pytest.mark.parametrize("option", ["--csv", "--json"])
def test_csv_and_json_stream_every_row(db_path: Path, option: str) -> None:
    query = "WITH RECURSIVE n(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM n WHERE x < 5000) SELECT x FROM n"
    result = orch_sql(db_path, query, option)
    assert result.exit_code == 0, result.output
    if option == "--json":
        assert json.loads(result.stdout) == [{"x": i} for i in range(1, 5001)]
    else:
        assert [int(r[0]) for r in list(csv.reader(io.StringIO(result.stdout)))[1:]] == list(range(1, 5001))


def test_rows_are_fetched_as_they_are_written(db_path: Path) -> None:
    with db.readonly.stream_readonly_query(f"sqlite:///{db_path}", INFINITE, timeout_s=5) as (columns, rows):
        first = [next(rows) for _ in range(3)]
    assert columns == ["x"] and first == [(1,), (2,), (3,)], "an endless query still yields its first rows"


def test_an_empty_json_result_is_an_empty_list(db_path: Path) -> None:
    result = orch_sql(db_path, "SELECT id FROM runs WHERE id < 0", "--json")
    assert json.loads(result.stdout) == []


def test_postgres_sessions_get_the_statement_timeout() -> None:
    options = db.readonly._read_only_connect_args("postgresql+psycopg2://orch@db/orch", 2.5)["options"]
    assert "-c statement_timeout=2500" in options and "default_transaction_read_only=on" in options
