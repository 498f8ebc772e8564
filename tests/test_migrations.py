"""Schema revisions, on SQLite and PostgreSQL: the revisions build exactly the models' schema, a new
database starts at head, and one at an older revision is refused until `orch db upgrade` moves it on."""

from __future__ import annotations

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import create_engine, inspect, select, text
from typer.testing import CliRunner

from db.errors import SchemaVersionError
from db.migrate import BASELINE, CONTEXT_OPTS, VERSION_TABLE, alembic_config, current_revision, head_revision
from db.models import Base, Experiment
from db.session import Database
from orchestrator.cli import app


def _schema(url: str) -> dict[str, object]:
    engine = create_engine(url.replace("postgresql://", "postgresql+psycopg://"))
    try:
        insp = inspect(engine)
        tables = sorted(insp.get_table_names())
        return {
            "tables": tables,
            "columns": {
                t: sorted((c["name"], str(c["type"]), c["nullable"]) for c in insp.get_columns(t))
                for t in tables
            },
            "indexes": {
                t: sorted((i["name"], tuple(i["column_names"])) for i in insp.get_indexes(t)) for t in tables
            },
            "unique": {
                t: sorted(tuple(u["column_names"]) for u in insp.get_unique_constraints(t)) for t in tables
            },
            "views": sorted(insp.get_view_names()),
        }
    finally:
        engine.dispose()


def _upgrade_to(url: str, revision: str) -> None:
    engine = create_engine(url)
    with engine.begin() as conn:
        command.upgrade(alembic_config(conn), revision)
    engine.dispose()


def test_revisions_form_one_line() -> None:
    script = ScriptDirectory.from_config(alembic_config())
    assert len(script.get_heads()) == 1, (
        f"several heads {script.get_heads()}: chain your revision on the other"
    )
    assert script.get_base() == BASELINE


def test_the_revisions_build_the_models_schema(any_db_url: str, tmp_path) -> None:
    """Every column the models have, a revision adds: `python -m db.migrate revision` writes it."""
    _upgrade_to(any_db_url, "head")
    engine = create_engine(any_db_url)
    with engine.connect() as conn:
        diff = compare_metadata(
            MigrationContext.configure(conn, opts={"compare_type": True, **CONTEXT_OPTS}), Base.metadata
        )
    engine.dispose()
    assert diff == [], f"the models and db/migrations/versions disagree: {diff}"
    if any_db_url.startswith("sqlite"):
        fresh = f"sqlite:///{tmp_path / 'fresh.db'}"
        Database(fresh).dispose()
        assert _schema(fresh) == _schema(any_db_url)


def test_a_new_database_is_created_at_head(any_db_url: str) -> None:
    database = Database(any_db_url)
    with database.engine.connect() as conn:
        assert current_revision(conn) == head_revision()
        assert conn.execute(text("SELECT count(*) FROM buffer_results")).scalar() == 0
    database.dispose()
    Database(any_db_url).dispose()  # and opened again as it is


def test_an_old_database_is_refused_then_upgraded(any_db_url: str) -> None:
    _upgrade_to(any_db_url, BASELINE)
    engine = create_engine(any_db_url)
    with engine.begin() as conn:  # a row written by the old orch survives the upgrade
        conn.execute(
            text("INSERT INTO experiments (name, spec_yaml, source, evaluate_json, created_at, status)"
                 " VALUES ('old', '', 'hopper', '{}', CURRENT_TIMESTAMP, 'finished')")
        )  # fmt: skip
    engine.dispose()
    with pytest.raises(SchemaVersionError, match=f"revision {BASELINE}, this orch needs") as info:
        Database(any_db_url)
    assert "orch db upgrade" in info.value.hint

    status = CliRunner().invoke(app, ["status", "--db", any_db_url])
    assert status.exit_code == 1
    assert "orch db upgrade" in status.stderr and "Traceback" not in status.output

    result = CliRunner().invoke(app, ["db", "upgrade", "--db", any_db_url])
    assert result.exit_code == 0, result.output
    assert f"{BASELINE} → {head_revision()}" in result.stdout
    database = Database(any_db_url)
    with database.session() as s:
        s.add(Experiment(name="new", spec_yaml="", source="hopper", evaluate_json="{}", provenance_json="{}"))
    with database.session() as s:
        assert sorted(s.scalars(select(Experiment.name))) == ["new", "old"]
    database.dispose()
    again = CliRunner().invoke(app, ["db", "upgrade", "--db", any_db_url])
    assert again.exit_code == 0 and "already at" in again.stdout


def test_a_database_from_before_migrations_is_the_baseline(any_db_url: str) -> None:
    _upgrade_to(any_db_url, BASELINE)
    engine = create_engine(any_db_url)
    with engine.begin() as conn:
        conn.execute(text(f"DROP TABLE {VERSION_TABLE}"))
    engine.dispose()
    with pytest.raises(SchemaVersionError, match=f"revision {BASELINE}"):
        Database(any_db_url)
    assert CliRunner().invoke(app, ["db", "upgrade", "--db", any_db_url]).exit_code == 0
    Database(any_db_url).dispose()


def test_a_database_newer_than_this_orch_is_refused(any_db_url: str) -> None:
    Database(any_db_url).dispose()
    engine = create_engine(any_db_url)
    with engine.begin() as conn:
        conn.execute(text(f"UPDATE {VERSION_TABLE} SET version_num = '9999'"))
    engine.dispose()
    with pytest.raises(SchemaVersionError, match="newer than this orch"):
        Database(any_db_url)


def test_upgrade_creates_an_empty_database(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'new.db'}"
    result = CliRunner().invoke(app, ["db", "upgrade", "--db", url])
    assert result.exit_code == 0, result.output
    assert f"(empty) → {head_revision()}" in result.stdout
    Database(url).dispose()


def test_an_optuna_study_in_the_same_database_leaves_both_working(tmp_path) -> None:
    """Optuna's storage keeps its own `alembic_version`; orch's revisions live in their own table."""
    import optuna

    url = f"sqlite:///{tmp_path / 'orch.db'}"
    Database(url).dispose()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name="s", storage=url)
    study.optimize(lambda trial: trial.suggest_float("x", 0, 1), n_trials=2)
    Database(url).dispose()  # orch still finds its own revision at head
    assert len(optuna.load_study(study_name="s", storage=url).trials) == 2
    engine = create_engine(url)
    with engine.connect() as conn:
        assert current_revision(conn) == head_revision()
        assert compare_metadata(MigrationContext.configure(conn, opts=CONTEXT_OPTS), Base.metadata) == []
    engine.dispose()
