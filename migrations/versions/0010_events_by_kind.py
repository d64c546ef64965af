"""an index of a job's metric events by kind, in order

``ix_events_job_type_kind_seq``: GET /series and /metrics?kind= read one kind of a job's metrics in
order; with only ``ix_events_job_type_seq`` they walked every metric event of the job and left out the
other kinds (a 200k-episode job's empty ``eval`` series cost a scan of all 200k rows).

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-18
"""

from __future__ import annotations

from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_events_job_type_kind_seq", "events", ["job_id", "type", "kind", "seq"])


def downgrade() -> None:
    op.drop_index("ix_events_job_type_kind_seq", table_name="events")
