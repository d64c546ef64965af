"""where a job's latest attempt resumed from; a worker's last write id; an index for the active-job count;
the health probe's row

``jobs.last_resume``: a JSON document written by the attempt that resumes a requeued job
(``worker/attempt.py``): its attempt number, the checkpoint and timestep it resumed from, how many
corrupt checkpoints it skipped, and whether it started over from timestep 0. Null for a job that never resumed.

``jobs.last_write_id``: the id of a worker's last write to the job, so that a write retried after a
commit whose answer was lost (a connection dropped as it committed) is not made twice.

``ix_jobs_owner_status``: the per-user active-job count that every submission runs reads the user's
queued, running and paused jobs only, not every job the user ever had.

``health_probe``: one row that ``/healthz`` rewrites, so a database that cannot be written (a full
disk, a read-only file, a lock held from outside) is reported as such (``db/health.py``).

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
        batch.add_column(sa.Column("last_write_id", sa.String(32)))
    op.create_index("ix_jobs_owner_status", "jobs", ["owner", "status"])
    probe = op.create_table(
        "health_probe",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=False),
        sa.Column("checked_at", sa.DateTime(timezone=True)),
    )
    op.bulk_insert(probe, [{"id": 1, "checked_at": None}])


def downgrade() -> None:
    op.drop_table("health_probe")
    op.drop_index("ix_jobs_owner_status", table_name="jobs")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("last_write_id")
        batch.drop_column("last_resume")
