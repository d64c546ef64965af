"""the metrics' series as packed arrays (``metric_chunks``), built from the stored metric events

GET /series read one row per point (its event and that event's JSON): 0.23 s for a 200k-episode job's
returns on SQLite. ``metric_chunks`` keeps each series (one metric of one kind of a job) as rows of
packed little-endian arrays (seqs int64, timesteps int64, values float64) that the service writes with
the events (``rltrain_service/jobs/metric_chunks.py``). This migration builds them for the events
stored before it: every non-superseded metric event with a kind and a timestep, each finite number of
its values a point, in seq order, 8,192 points a row (what the service writes). It reads the events
one job at a time, a page of 20,000 at a time; a database with millions of metric events takes a
while, once.

This file packs the arrays itself rather than importing the service's module, so that it keeps
building what revision 0011 means whatever that module becomes.

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-18
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import sqlalchemy as sa
from alembic import op

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None

CHUNK_POINTS = 8192
PAGE = 20_000


def upgrade() -> None:
    op.create_table(
        "metric_chunks",
        sa.Column("job_id", sa.String(), sa.ForeignKey("jobs.id", ondelete="CASCADE"), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("name", sa.Text(), nullable=False),
        sa.Column("first_seq", sa.BigInteger(), nullable=False),
        sa.Column("last_seq", sa.BigInteger(), nullable=False),
        sa.Column("points", sa.Integer(), nullable=False),
        sa.Column("seqs", sa.LargeBinary(), nullable=False),
        sa.Column("timesteps", sa.LargeBinary(), nullable=False),
        sa.Column("metric_values", sa.LargeBinary(), nullable=False),
        sa.PrimaryKeyConstraint("job_id", "kind", "name", "first_seq"),
    )
    bind = op.get_bind()
    events = sa.table("events", sa.column("job_id", sa.String()), sa.column("seq", sa.BigInteger()),
                      sa.column("type", sa.String()), sa.column("kind", sa.String()),
                      sa.column("timestep", sa.BigInteger()), sa.column("data", sa.JSON()),
                      sa.column("superseded", sa.Boolean()))
    chunks = sa.table("metric_chunks", *(sa.column(name) for name in (
        "job_id", "kind", "name", "first_seq", "last_seq", "points", "seqs", "timesteps", "metric_values")))
    metric = (events.c.type == "metric", events.c.superseded.is_(False), events.c.kind.is_not(None),
              events.c.timestep.is_not(None))
    job_ids = bind.execute(sa.select(events.c.job_id).where(*metric).distinct()).scalars().all()
    for job_id in job_ids:
        pending: Pending = {}
        after = -1
        while True:
            rows = bind.execute(sa.select(events.c.seq, events.c.kind, events.c.timestep, events.c.data)
                                .where(events.c.job_id == job_id, events.c.seq > after, *metric)
                                .order_by(events.c.seq).limit(PAGE)).all()
            if not rows:
                break
            after = rows[-1].seq
            for row in rows:
                for name, value in ((row.data or {}).get("values") or {}).items():
                    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                        pending.setdefault((row.kind, name), []).append((row.seq, int(row.timestep), float(value)))
            _write_full_chunks(bind, chunks, job_id, pending, keep_partial=True)
        _write_full_chunks(bind, chunks, job_id, pending, keep_partial=False)


Pending = dict[tuple[str, str], list[tuple[int, int, float]]]  # (kind, name) -> its (seq, timestep, value)


def _write_full_chunks(bind: Any, chunks: Any, job_id: str, pending: Pending, keep_partial: bool) -> None:
    """Write each series' chunks of ``CHUNK_POINTS``; the last, shorter one too unless ``keep_partial``."""
    rows = []
    for (kind, name), points in pending.items():
        full = len(points) - len(points) % CHUNK_POINTS if keep_partial else len(points)
        for start in range(0, full, CHUNK_POINTS):
            part = points[start:min(start + CHUNK_POINTS, full)]
            seqs, timesteps, values = zip(*part, strict=True)
            rows.append({"job_id": job_id, "kind": kind, "name": name, "first_seq": seqs[0], "last_seq": seqs[-1],
                         "points": len(part), "seqs": np.asarray(seqs, dtype="<i8").tobytes(),
                         "timesteps": np.asarray(timesteps, dtype="<i8").tobytes(),
                         "metric_values": np.asarray(values, dtype="<f8").tobytes()})
        del points[:full]
    if rows:
        bind.execute(chunks.insert(), rows)


def downgrade() -> None:
    op.drop_table("metric_chunks")
