"""the per-minute submission budget in the database (``submissions``)

Each API process counted its users' submissions in its own memory, so with several API processes (or
replicas sharing one PostgreSQL) each one allowed the whole budget. One row per accepted submission of
the last minute, written in the transaction that stores it (rltrain_service/jobs/budget.py), is one
count for all of them. Nothing to backfill: the window is a minute.

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-20
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0012"
down_revision = "0011"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "submissions",
        sa.Column("pk", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), primary_key=True, autoincrement=True),
        sa.Column("owner", sa.String(100), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_submissions_owner_at", "submissions", ["owner", "at"])


def downgrade() -> None:
    op.drop_index("ix_submissions_owner_at", table_name="submissions")
    op.drop_table("submissions")
