"""jobs, events and checkpoints

Revision ID: 0001
Revises:
Create Date: 2026-12-13
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

BigPK = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
When = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "jobs",
        sa.Column("pk", BigPK, primary_key=True, autoincrement=True),
        sa.Column("id", sa.String(40), nullable=False, unique=True),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("agent", sa.String(64), nullable=False),
        sa.Column("env", sa.String(64), nullable=False),
        sa.Column("env_kwargs", sa.JSON(), nullable=False),
        sa.Column("hyperparameters", sa.JSON(), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("total_timesteps", sa.BigInteger()),
        sa.Column("total_episodes", sa.BigInteger()),
        sa.Column("eval_every_timesteps", sa.BigInteger()),
        sa.Column("eval_episodes", sa.Integer(), nullable=False),
        sa.Column("stop_on_eval_return", sa.Float()),
        sa.Column("solved_return", sa.Float()),
        sa.Column("checkpoint_every_timesteps", sa.BigInteger()),
        sa.Column("checkpoint_keep_last", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(200)),
        sa.Column("tags", sa.JSON(), nullable=False),
        sa.Column("priority", sa.Integer(), nullable=False),
        sa.Column("created_at", When, nullable=False),
        sa.Column("started_at", When),
        sa.Column("finished_at", When),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("worker_id", sa.String(200)),
        sa.Column("lease_token", sa.String(64)),
        sa.Column("lease_expires_at", When),
        sa.Column("heartbeat_at", When),
        sa.Column("cancel_requested", sa.Boolean(), nullable=False),
        sa.Column("progress_timesteps", sa.BigInteger(), nullable=False),
        sa.Column("progress_episodes", sa.BigInteger(), nullable=False),
        sa.Column("steps_per_second", sa.Float()),
        sa.Column("progress_updated_at", When),
        sa.Column("last_eval_return", sa.Float()),
        sa.Column("best_eval_return", sa.Float()),
        sa.Column("solved", sa.Boolean(), nullable=False),
        sa.Column("mean_return_last_100", sa.Float()),
        sa.Column("error_code", sa.String(64)),
        sa.Column("error_message", sa.Text()),
        sa.Column("last_seq", sa.BigInteger(), nullable=False),
    )
    op.create_index("ix_jobs_queue", "jobs", ["status", "priority", "pk"])
    op.create_table(
        "events",
        sa.Column("pk", BigPK, primary_key=True, autoincrement=True),
        sa.Column("job_id", sa.String(40), sa.ForeignKey("jobs.id", ondelete="CASCADE"), nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=False),
        sa.Column("type", sa.String(16), nullable=False),
        sa.Column("kind", sa.String(16)),
        sa.Column("timestep", sa.BigInteger()),
        sa.Column("episode", sa.BigInteger()),
        sa.Column("time", When, nullable=False),
        sa.Column("data", sa.JSON(), nullable=False),
        sa.UniqueConstraint("job_id", "seq", name="uq_events_job_seq"),
    )
    op.create_index("ix_events_job_type_seq", "events", ["job_id", "type", "seq"])
    op.create_table(
        "checkpoints",
        sa.Column("pk", BigPK, primary_key=True, autoincrement=True),
        sa.Column("id", sa.String(40), nullable=False, unique=True),
        sa.Column("job_id", sa.String(40), sa.ForeignKey("jobs.id", ondelete="CASCADE"), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("timestep", sa.BigInteger(), nullable=False),
        sa.Column("episode", sa.BigInteger(), nullable=False),
        sa.Column("eval_return", sa.Float()),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("size_bytes", sa.BigInteger(), nullable=False),
        sa.Column("created_at", When, nullable=False),
        sa.Column("payload", sa.LargeBinary(), nullable=False),
    )
    op.create_index("ix_checkpoints_job_id", "checkpoints", ["job_id"])


def downgrade() -> None:
    op.drop_table("checkpoints")
    op.drop_table("events")
    op.drop_table("jobs")
