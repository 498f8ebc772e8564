"""runs started from another run's snapshot (init_from)

Revision ID: 0008
Revises: 0007
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("init_snapshot_id", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("init_uri", sa.Text(), nullable=True))
        batch.add_column(sa.Column("init_origin", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("init_origin")
        batch.drop_column("init_uri")
        batch.drop_column("init_snapshot_id")
