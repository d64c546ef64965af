"""executors and placement: who can train what, and why a queued job waits

``executors``: each claimer (a local worker, or the Ray executor's claimer) records the nodes it can
place jobs on, with their total CPUs, GPUs and memory, and renews the row while it runs; the API refuses
a job no live executor could ever place (jobs/capacity.py). ``jobs.queued_reason``: why a queued job
is not claimed (no node has what its ``resources`` ask for), cleared when it is claimed.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "executors",
        sa.Column("id", sa.String(200), primary_key=True),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("nodes", sa.JSON(), nullable=False),
        sa.Column("seen_at", sa.DateTime(timezone=True), nullable=False),
    )
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("queued_reason", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("queued_reason")
    op.drop_table("executors")
