"""evaluations.status and error, returns nullable

Revision ID: 0004
Revises: 0003
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

# the view as it is from this revision on: it gains the evaluation's status
BUFFER_RESULTS_VIEW = """
CREATE VIEW buffer_results AS
SELECT e.name AS experiment, r.id AS run_id, r.algorithm AS algorithm, r.clip AS clip, r.seed AS seed,
       s.role AS role, s.iteration AS iteration, s.timesteps AS timesteps, t.name AS target,
       v.episodes AS episodes, v.mean_return AS mean_return, v.std_return AS std_return,
       s.id AS snapshot_id, r.key AS run_key, v.mean_length AS mean_length, v.status AS status
FROM evaluations v
JOIN snapshots s ON s.id = v.snapshot_id
JOIN runs r ON r.id = s.run_id
JOIN experiments e ON e.id = r.experiment_id
JOIN target_envs t ON t.id = v.target_env_id
"""

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.execute("DROP VIEW buffer_results")  # SQLite rebuilds the tables under it
    with op.batch_alter_table("episodes", schema=None) as batch_op:
        batch_op.alter_column("return", existing_type=sa.FLOAT(), nullable=True)

    with op.batch_alter_table("evaluations", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column(
                "status",
                sa.Enum("ok", "non_finite", "failed", name="evaluation_status", native_enum=False, length=16),
                nullable=False,
                server_default="ok",  # what every evaluation recorded before was
            )
        )
        batch_op.add_column(sa.Column("error", sa.Text(), nullable=True))
        batch_op.alter_column("mean_return", existing_type=sa.FLOAT(), nullable=True)
        batch_op.alter_column("std_return", existing_type=sa.FLOAT(), nullable=True)
        batch_op.alter_column("mean_length", existing_type=sa.FLOAT(), nullable=True)
    op.execute(BUFFER_RESULTS_VIEW)


def downgrade() -> None:
    op.execute("DROP VIEW buffer_results")
    with op.batch_alter_table("evaluations", schema=None) as batch_op:
        batch_op.alter_column("mean_length", existing_type=sa.FLOAT(), nullable=False)
        batch_op.alter_column("std_return", existing_type=sa.FLOAT(), nullable=False)
        batch_op.alter_column("mean_return", existing_type=sa.FLOAT(), nullable=False)
        batch_op.drop_column("error")
        batch_op.drop_column("status")

    with op.batch_alter_table("episodes", schema=None) as batch_op:
        batch_op.alter_column("return", existing_type=sa.FLOAT(), nullable=False)
    op.execute(BUFFER_RESULTS_VIEW.replace(", v.status AS status", ""))
