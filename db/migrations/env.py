"""Alembic's environment: run with the connection db.migrate hands over (there is no alembic.ini)."""

from __future__ import annotations

from alembic import context

from db.migrate import VERSION_TABLE, only_orch_tables
from db.models import Base

connection = context.config.attributes["connection"]
context.configure(
    connection=connection,
    target_metadata=Base.metadata,
    render_as_batch=connection.dialect.name == "sqlite",  # SQLite alters a table by copying it
    compare_type=True,
    version_table=VERSION_TABLE,
    include_object=only_orch_tables,
)
with context.begin_transaction():
    context.run_migrations()
