"""packed groups: how many of a group's seeds one worker trains together as one batched model

``groups.pack``: 1 (each seed its own worker process, as before), or up to that many of the group's
queued jobs claimed together and trained packed (``agents/packed.py``).

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("groups") as batch:
        batch.add_column(sa.Column("pack", sa.Integer(), nullable=False, server_default="1"))


def downgrade() -> None:
    with op.batch_alter_table("groups") as batch:
        batch.drop_column("pack")
