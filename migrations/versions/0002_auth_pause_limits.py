"""api keys and job owners; pause, time limits, idempotent submission

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

BigPK = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
When = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "api_keys",
        sa.Column("pk", BigPK, primary_key=True, autoincrement=True),
        sa.Column("id", sa.String(40), nullable=False, unique=True),
        sa.Column("user", sa.String(100), nullable=False),
        sa.Column("name", sa.String(200)),
        sa.Column("prefix", sa.String(16), nullable=False),
        sa.Column("key_hash", sa.String(64), nullable=False, unique=True),
        sa.Column("created_at", When, nullable=False),
        sa.Column("revoked_at", When),
        sa.Column("last_used_at", When),
    )
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("owner", sa.String(100), nullable=False, server_default="local"))
        batch.add_column(sa.Column("pause_requested", sa.Boolean(), nullable=False, server_default=sa.false()))
        batch.add_column(sa.Column("time_limit_seconds", sa.Float()))
        batch.add_column(sa.Column("running_seconds", sa.Float(), nullable=False, server_default="0"))
        batch.add_column(sa.Column("idempotency_key", sa.String(200)))
        batch.add_column(sa.Column("request_fingerprint", sa.String(64)))
        batch.create_index("ix_jobs_owner", ["owner", "pk"])
        batch.create_index("uq_jobs_owner_idempotency_key", ["owner", "idempotency_key"], unique=True)


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_index("uq_jobs_owner_idempotency_key")
        batch.drop_index("ix_jobs_owner")
        for column in ("request_fingerprint", "idempotency_key", "running_seconds", "time_limit_seconds",
                       "pause_requested", "owner"):
            batch.drop_column(column)
    op.drop_table("api_keys")
