"""time-based periodic checkpoints: jobs.checkpoint_every_seconds

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # Jobs stored before this keep what they were created with (every_timesteps, no time-based saves).
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("checkpoint_every_seconds", sa.Float()))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("checkpoint_every_seconds")
