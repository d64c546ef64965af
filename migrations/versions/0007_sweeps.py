"""hyperparameter sweeps and their trials; why a job was cancelled

``sweeps``: one row per ``POST /sweeps`` (owner, status, the validated request, an optional
Idempotency-Key). ``sweep_trials``: one row
per trial (its number, hyperparameters, the group of seeds that trains them, its state, objective and
the aggregate at each evaluation; a trial whose sampled hyperparameters the agent refused has no group
and says why). ``jobs.cancel_reason``: a cancel asked for by something other than the
job's owner (``pruned`` by a sweep) becomes the cancelled job's error code.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-17
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None

PK = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def upgrade() -> None:
    op.create_table(
        "sweeps",
        sa.Column("pk", PK, primary_key=True, autoincrement=True),
        sa.Column("id", sa.String(40), nullable=False, unique=True),
        sa.Column("owner", sa.String(100), nullable=False),
        sa.Column("name", sa.String(200)),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("finished_at", sa.DateTime(timezone=True)),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("request", sa.JSON(), nullable=False),
        sa.Column("idempotency_key", sa.String(200)),
        sa.Column("request_fingerprint", sa.String(64)),
    )
    op.create_index("uq_sweeps_owner_idempotency_key", "sweeps", ["owner", "idempotency_key"], unique=True)
    op.create_index("ix_sweeps_owner", "sweeps", ["owner", "pk"])
    op.create_index("ix_sweeps_status", "sweeps", ["status"])
    op.create_table(
        "sweep_trials",
        sa.Column("pk", PK, primary_key=True, autoincrement=True),
        sa.Column("sweep_id", sa.String(40), sa.ForeignKey("sweeps.id", ondelete="CASCADE"), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("params", sa.JSON(), nullable=False),
        sa.Column("group_id", sa.String(40), sa.ForeignKey("groups.id")),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("error", sa.Text()),
        sa.Column("objective", sa.Float()),
        sa.Column("intermediate", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("finished_at", sa.DateTime(timezone=True)),
        sa.UniqueConstraint("sweep_id", "number", name="uq_sweep_trials_number"),
    )
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("cancel_reason", sa.String(64)))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("cancel_reason")
    op.drop_table("sweep_trials")
    op.drop_index("uq_sweeps_owner_idempotency_key", table_name="sweeps")
    op.drop_index("ix_sweeps_status", table_name="sweeps")
    op.drop_index("ix_sweeps_owner", table_name="sweeps")
    op.drop_table("sweeps")
