"""groups of jobs that differ only in their seed; where a job trains

``groups``: one row per ``POST /groups`` (its owner, the resolved spec its seeds share, the seeds, an
optional Idempotency-Key); ``jobs.group_id`` points each seed's job at its group.

``jobs.runtime``: what the worker that claimed the job's latest attempt trains it with (library
versions, device), the part of the job's manifest that the spec does not hold.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-17
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "groups",
        sa.Column("pk", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), primary_key=True, autoincrement=True),
        sa.Column("id", sa.String(40), nullable=False, unique=True),
        sa.Column("owner", sa.String(100), nullable=False),
        sa.Column("name", sa.String(200)),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("spec", sa.JSON(), nullable=False),
        sa.Column("seeds", sa.JSON(), nullable=False),
        sa.Column("idempotency_key", sa.String(200)),
        sa.Column("request_fingerprint", sa.String(64)),
    )
    op.create_index("ix_groups_owner", "groups", ["owner", "pk"])
    op.create_index("uq_groups_owner_idempotency_key", "groups", ["owner", "idempotency_key"], unique=True)
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("group_id", sa.String(40)))
        batch.add_column(sa.Column("runtime", sa.JSON()))
        batch.create_foreign_key("fk_jobs_group_id", "groups", ["group_id"], ["id"], ondelete="SET NULL")
        batch.create_index("ix_jobs_group", ["group_id"])


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_index("ix_jobs_group")
        batch.drop_constraint("fk_jobs_group_id", type_="foreignkey")
        batch.drop_column("runtime")
        batch.drop_column("group_id")
    op.drop_index("uq_groups_owner_idempotency_key", table_name="groups")
    op.drop_index("ix_groups_owner", table_name="groups")
    op.drop_table("groups")
