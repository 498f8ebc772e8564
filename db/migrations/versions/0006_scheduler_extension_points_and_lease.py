"""scheduler extension points and lease

Revision ID: 0006
Revises: 0005
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

# the views as they are from this revision on: buffer_results keeps to the experiment's own protocol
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
WHERE v.purpose = 'protocol'
"""
VALIDATION_RESULTS_VIEW = """
CREATE VIEW validation_results AS
SELECT e.name AS experiment, r.id AS run_id, r.algorithm AS algorithm, r.clip AS clip, r.seed AS seed,
       s.role AS role, s.iteration AS iteration, s.timesteps AS timesteps, t.name AS target,
       v.purpose AS purpose, q.episodes AS budget_episodes, q.steps_per_seed AS steps_per_seed,
       q.deterministic AS deterministic, v.episodes AS episodes, v.mean_return AS mean_return,
       v.std_return AS std_return, s.id AS snapshot_id, r.key AS run_key, v.mean_length AS mean_length,
       v.request_id AS request_id, v.status AS status
FROM evaluations v
JOIN evaluation_requests q ON q.id = v.request_id
JOIN snapshots s ON s.id = v.snapshot_id
JOIN runs r ON r.id = s.run_id
JOIN experiments e ON e.id = r.experiment_id
JOIN target_envs t ON t.id = v.target_env_id
WHERE v.purpose <> 'protocol'
"""

# names for the unnamed unique constraint of 0001, so that it can be dropped (SQLite rebuilds the table)
NAMING = {"uq": "uq_%(table_name)s_%(column_0_name)s"}
OLD_UNIQUE = {"postgresql": "evaluations_snapshot_id_target_env_id_key"}

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def _views(create: bool) -> None:
    for view in (BUFFER_RESULTS_VIEW, VALIDATION_RESULTS_VIEW) if create else ():
        if op.get_bind().dialect.name != "sqlite":
            view = view.replace("CREATE VIEW", "CREATE OR REPLACE VIEW")
        op.execute(view)


def upgrade() -> None:
    op.execute("DROP VIEW IF EXISTS buffer_results")  # SQLite rebuilds the tables under it
    op.create_table(
        "experiment_leases",
        sa.Column("experiment_id", sa.Integer(), nullable=False),
        sa.Column("token", sa.Integer(), nullable=False),
        sa.Column("host", sa.String(length=256), nullable=False),
        sa.Column("pid", sa.Integer(), nullable=False),
        sa.Column("process_start", sa.String(length=32), nullable=True),
        sa.Column("renewed_at", sa.DateTime(), nullable=False),
        sa.Column("released_at", sa.DateTime(), nullable=True),
        sa.ForeignKeyConstraint(["experiment_id"], ["experiments.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("experiment_id"),
    )
    op.create_table(
        "evaluation_requests",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("experiment_id", sa.Integer(), nullable=False),
        sa.Column("snapshot_id", sa.Integer(), nullable=False),
        sa.Column("target_env_id", sa.Integer(), nullable=False),
        sa.Column("episodes", sa.Integer(), nullable=False),
        sa.Column("steps_per_seed", sa.Integer(), nullable=False),
        sa.Column("deterministic", sa.Boolean(), nullable=False),
        sa.Column("purpose", sa.String(length=32), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["experiment_id"], ["experiments.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["snapshot_id"], ["snapshots.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(
            ["target_env_id"],
            ["target_envs.id"],
        ),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint(
            "experiment_id",
            "snapshot_id",
            "target_env_id",
            "purpose",
            "episodes",
            "steps_per_seed",
            "deterministic",
        ),
    )
    with op.batch_alter_table("evaluation_requests", schema=None) as batch_op:
        batch_op.create_index("ix_evaluation_requests_experiment", ["experiment_id", "id"], unique=False)

    dialect = op.get_bind().dialect.name
    with op.batch_alter_table("evaluations", schema=None, naming_convention=NAMING) as batch_op:
        batch_op.drop_constraint(OLD_UNIQUE.get(dialect, "uq_evaluations_snapshot_id"), type_="unique")
        batch_op.add_column(
            sa.Column("purpose", sa.String(length=32), server_default="protocol", nullable=False)
        )
        batch_op.add_column(sa.Column("budget", sa.String(length=64), server_default="", nullable=False))
        batch_op.add_column(sa.Column("request_id", sa.Integer(), nullable=True))
        batch_op.create_index("ix_evaluations_request", ["request_id"], unique=False)
        batch_op.create_unique_constraint(
            "uq_evaluations_protocol", ["snapshot_id", "target_env_id", "purpose", "budget"]
        )
        batch_op.create_foreign_key(
            "fk_evaluations_request", "evaluation_requests", ["request_id"], ["id"], ondelete="SET NULL"
        )

    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column(
                "stop_status",
                sa.Enum(
                    "pending",
                    "running",
                    "finished",
                    "failed",
                    "cancelled",
                    "pruned",
                    name="run_stop_status",
                    native_enum=False,
                    length=16,
                ),
                nullable=True,
            )
        )
        batch_op.add_column(sa.Column("stop_reason", sa.Text(), nullable=True))

    with op.batch_alter_table("schedulers", schema=None) as batch_op:
        batch_op.add_column(sa.Column("process_start", sa.String(length=32), nullable=True))
    _views(create=True)


def downgrade() -> None:
    op.execute("DROP VIEW IF EXISTS validation_results")
    op.execute("DROP VIEW IF EXISTS buffer_results")
    with op.batch_alter_table("schedulers", schema=None) as batch_op:
        batch_op.drop_column("process_start")

    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.drop_column("stop_reason")
        batch_op.drop_column("stop_status")

    with op.batch_alter_table("evaluations", schema=None) as batch_op:
        batch_op.drop_constraint("fk_evaluations_request", type_="foreignkey")
        batch_op.drop_constraint("uq_evaluations_protocol", type_="unique")
        batch_op.drop_index("ix_evaluations_request")
        batch_op.drop_column("request_id")
        batch_op.drop_column("budget")
        batch_op.drop_column("purpose")
        batch_op.create_unique_constraint("uq_evaluations_snapshot_id", ["snapshot_id", "target_env_id"])

    with op.batch_alter_table("evaluation_requests", schema=None) as batch_op:
        batch_op.drop_index("ix_evaluation_requests_experiment")

    op.drop_table("evaluation_requests")
    op.drop_table("experiment_leases")
    op.execute(BUFFER_RESULTS_VIEW.replace("WHERE v.purpose = 'protocol'\n", ""))
