"""tuning studies and trials

Revision ID: 0007
Revises: 0006
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "tuning_studies",
        sa.Column("experiment_id", sa.Integer(), nullable=False),
        sa.Column("study_name", sa.String(length=128), nullable=False),
        sa.Column("spec_yaml", sa.Text(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("finished_at", sa.DateTime(), nullable=True),
        sa.Column("chosen_run_id", sa.Integer(), nullable=True),
        sa.Column("chosen_iteration", sa.Integer(), nullable=True),
        sa.ForeignKeyConstraint(
            ["chosen_run_id"],
            ["runs.id"],
        ),
        sa.ForeignKeyConstraint(["experiment_id"], ["experiments.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("experiment_id"),
        sa.UniqueConstraint("study_name"),
    )
    op.create_table(
        "tuning_trials",
        sa.Column("experiment_id", sa.Integer(), nullable=False),
        sa.Column("trial_number", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["experiment_id"], ["experiments.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("experiment_id", "trial_number"),
    )


def downgrade() -> None:
    op.drop_table("tuning_trials")
    op.drop_table("tuning_studies")
