"""a deleted run leaves a study's choice NULL; fine-tuned runs forget starts whose snapshot is gone

Revision ID: 0009
Revises: 0008

`tuning_studies.chosen_run_id` had no ON DELETE rule, so deleting a finished study's runs failed: it
is SET NULL now. `runs.init_snapshot_id` is set NULL wherever its snapshot row is gone or is another
object than the run's `init_uri` (an id SQLite reused after a delete); `init_uri` and `init_origin`
keep where the run started. From this revision on, every deletion of snapshots does the same
(`db.models.forget_starts`).
"""

from __future__ import annotations

from alembic import op

from db.models import VIEWS

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None

NAMING = {"fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s"}
"""names SQLite's unnamed foreign key, so that batch mode can drop it"""
NEW_FK = "fk_tuning_studies_chosen_run_id_runs"


def _old_fk() -> str:
    """The name of 0007's unnamed foreign key: PostgreSQL's own, or NAMING's on SQLite."""
    if op.get_bind().dialect.name == "sqlite":
        return NEW_FK
    return "tuning_studies_chosen_run_id_fkey"


def _views(create: bool) -> None:
    """Drop the views (SQLite rebuilds the table under them), or create them as the models define them
    (unchanged since 0006)."""
    if not create:
        op.execute("DROP VIEW IF EXISTS buffer_results")
        op.execute("DROP VIEW IF EXISTS validation_results")
        return
    for view in VIEWS:
        if op.get_bind().dialect.name != "sqlite":
            view = view.replace("CREATE VIEW IF NOT EXISTS", "CREATE OR REPLACE VIEW")
        op.execute(view)


def upgrade() -> None:
    op.execute(
        "UPDATE runs SET init_snapshot_id = NULL WHERE init_snapshot_id IS NOT NULL AND NOT EXISTS "
        "(SELECT 1 FROM snapshots s WHERE s.id = runs.init_snapshot_id AND s.uri = runs.init_uri)"
    )
    _views(create=False)
    with op.batch_alter_table("tuning_studies", naming_convention=NAMING) as batch:
        batch.drop_constraint(_old_fk(), type_="foreignkey")
        batch.create_foreign_key(NEW_FK, "runs", ["chosen_run_id"], ["id"], ondelete="SET NULL")
    _views(create=True)


def downgrade() -> None:
    _views(create=False)
    with op.batch_alter_table("tuning_studies", naming_convention=NAMING) as batch:
        batch.drop_constraint(NEW_FK, type_="foreignkey")
        batch.create_foreign_key(_old_fk(), "runs", ["chosen_run_id"], ["id"])
    _views(create=True)
