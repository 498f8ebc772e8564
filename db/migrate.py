"""Schema revisions (Alembic, scripts in db/migrations/versions/): create, check and upgrade a database.

A new database is created from the models at the newest revision (head) and stamped with it; an
existing one must be at head, or it is refused with the hint to run `orch db upgrade`. A database made
before migrations existed (a ``schema_info`` table, no revision table) is at the baseline revision.

Adding a column: change db/models.py, then ``python -m db.migrate revision -m "what it adds"`` writes a
revision script chained on head with the difference (check and tidy it); tests/test_migrations.py fails
while the models and the revisions disagree.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import subprocess
import tempfile
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import insert, inspect, text
from sqlalchemy.engine import Connection, Engine

from db.errors import NewerSchemaError, SchemaVersionError
from db.models import SCHEMA_VERSION, VIEWS, Base, SchemaInfo

MIGRATIONS = Path(__file__).parent / "migrations"
BASELINE = "0001"
"""the revision of the schema as it was when migrations began"""
UPGRADE_HINT = "run `orch db upgrade` (with the same --db / ORCH_DB_URL) after backing the database up"


VERSION_TABLE = "orch_schema_revision"
"""orch's own revision table: Optuna's storage, in the same database, keeps its own `alembic_version`"""


def only_orch_tables(obj: Any, name: str | None, type_: str, reflected: bool, compare_to: Any) -> bool:
    """Autogenerate compares orch's tables only (Optuna's live beside them)."""
    return not (type_ == "table" and reflected and compare_to is None)


CONTEXT_OPTS: dict[str, Any] = {"version_table": VERSION_TABLE, "include_object": only_orch_tables}


def alembic_config(connection: Connection | None = None) -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    config.attributes["connection"] = connection
    return config


@functools.cache
def head_revision() -> str:
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    assert head is not None, "db/migrations/versions has no revision"
    return head


def known_revisions() -> set[str]:
    return {s.revision for s in ScriptDirectory.from_config(alembic_config()).walk_revisions()}


def current_revision(conn: Connection) -> str | None:
    """The database's revision: None for an empty database, BASELINE for one made before migrations."""
    revision = MigrationContext.configure(conn, opts=CONTEXT_OPTS).get_current_revision()
    if revision is None and inspect(conn).has_table(SchemaInfo.__tablename__):
        return BASELINE
    return revision


def create_at_head(conn: Connection) -> None:
    """Today's schema from the models, stamped with the head revision (no revision runs)."""
    Base.metadata.create_all(conn)
    for view in VIEWS:
        if conn.dialect.name != "sqlite":
            view = view.replace("CREATE VIEW IF NOT EXISTS", "CREATE OR REPLACE VIEW")
        conn.execute(text(view))
    if conn.execute(text("SELECT count(*) FROM schema_info")).scalar() == 0:
        conn.execute(insert(SchemaInfo).values(version=SCHEMA_VERSION))
    MigrationContext.configure(conn, opts=CONTEXT_OPTS).stamp(
        ScriptDirectory.from_config(alembic_config()), head_revision()
    )


def ensure_current(engine: Engine, url: str) -> None:
    """Create an empty database at head; refuse one at any other revision."""
    with engine.begin() as conn:
        revision = current_revision(conn)
        if revision is None:
            create_at_head(conn)
            return
    check_revision(revision, url)


def check_current(engine: Engine, url: str) -> None:
    """Refuse a database at another revision than head; an empty one passes (nothing is created)."""
    with engine.connect() as conn:
        revision = current_revision(conn)
    if revision is not None:
        check_revision(revision, url)


def check_revision(revision: str, url: str) -> None:
    head = head_revision()
    if revision == head:
        return
    if revision not in known_revisions():
        raise NewerSchemaError(
            f"database {url} is at schema revision {revision}, newer than this orch knows (head {head})",
            hint="install the orch that last upgraded this database",
        )
    raise SchemaVersionError(
        f"database {url} is at schema revision {revision}, this orch needs {head}", hint=UPGRADE_HINT
    )


def upgrade(engine: Engine, target: str = "head") -> tuple[str | None, str]:
    """Bring the database to `target` (head by default); (revision before, revision after).

    A database at a revision this orch does not know (a newer orch's) is refused before anything
    runs. On SQLite the revisions run with foreign keys off: a revision that rebuilds a table (SQLite's
    way to change a constraint) drops the old one, and with foreign keys on that drop would delete
    every row referencing it through ON DELETE CASCADE. The foreign keys are checked afterwards.
    """
    with engine.connect() as conn:
        sqlite = conn.dialect.name == "sqlite"
        if sqlite:  # outside a transaction, where SQLite honours it
            conn.exec_driver_sql("PRAGMA foreign_keys=OFF")
            conn.commit()
        try:
            with conn.begin():
                before = current_revision(conn)
                if before is not None and before not in known_revisions():
                    raise NewerSchemaError(
                        f"the database is at schema revision {before}, newer than this orch's head "
                        f"{head_revision()}: it cannot be upgraded by this orch",
                        hint="install the orch that last upgraded this database",
                    )
                if before is None and target == "head":
                    create_at_head(conn)
                    return None, head_revision()
                if (
                    before == BASELINE
                    and MigrationContext.configure(conn, opts=CONTEXT_OPTS).get_current_revision() is None
                ):
                    command.stamp(alembic_config(conn), BASELINE)
                command.upgrade(alembic_config(conn), target)
                if sqlite:
                    broken = conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                    if broken:
                        raise RuntimeError(f"the upgrade left rows whose foreign keys dangle: {broken[:5]}")
                after = MigrationContext.configure(conn, opts=CONTEXT_OPTS).get_current_revision()
        finally:
            if sqlite:
                conn.exec_driver_sql("PRAGMA foreign_keys=ON")
                conn.commit()
    assert after is not None
    return before, after


def _new_revision(message: str) -> None:
    """Write a revision script with the difference between the models and a database at head."""
    from sqlalchemy import create_engine

    with tempfile.TemporaryDirectory() as tmp:
        engine = create_engine(f"sqlite:///{Path(tmp) / 'head.db'}")
        with engine.begin() as conn:
            command.upgrade(alembic_config(conn), "head")
        number = len(known_revisions()) + 1
        with engine.begin() as conn:
            script = command.revision(
                alembic_config(conn), message=message, autogenerate=True, rev_id=f"{number:04d}"
            )
        engine.dispose()
    path = str(getattr(script, "path", script))
    lines = Path(path).read_text().splitlines(keepends=True)
    Path(path).write_text("".join(x for x in lines if not x.lstrip().startswith("# ### ")))
    with contextlib.suppress(OSError):
        subprocess.run(["ruff", "format", "--quiet", path], check=False)
    print(f"wrote {path}: read it, tidy it, and run tests/test_migrations.py")


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m db.migrate")
    sub = parser.add_subparsers(dest="command", required=True)
    revision = sub.add_parser("revision", help="write a new revision from the models' changes")
    revision.add_argument("-m", "--message", required=True)
    args = parser.parse_args()
    if args.command == "revision":
        _new_revision(args.message)


if __name__ == "__main__":
    main()
