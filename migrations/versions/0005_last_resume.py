"""where a job's latest attempt resumed from: jobs.last_resume

A JSON document written by the attempt that resumes a requeued job (``worker/attempt.py``): its attempt
number, the checkpoint and timestep it resumed from, how many corrupt checkpoints it skipped, and
whether it started over from timestep 0. Null for a job that never resumed.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("last_resume", sa.JSON()))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("last_resume")
