"""One metric of one job as a series for a chart, downsampled to a bounded number of points that keep
each bucket's min and max (as W&B's charts do), so the page of a million-step job loads as fast as a
short one's. ``downsample`` makes the buckets (``tests/test_series.py`` holds it to a plain loop);
``read_series`` reads the points from their packed copy (``metric_chunks``) and buckets them.

Before the packed copy, SQLite read each point's event row and its JSON (0.23 s for 200k points, most
of it the driver's tuples) and PostgreSQL bucketed in SQL with ``NTILE``; both read the chunks now.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy import func, select

from rltrain_service.db.engine import Database
from rltrain_service.db.models import EVENTS
from rltrain_service.jobs import metric_chunks


@dataclass(frozen=True)
class Series:
    timestep: list[int]
    value: list[float]  # the point itself, or its bucket's mean when downsampled
    min: list[float]
    max: list[float]
    points: int  # how many points the metric has in all
    last_seq: int  # the newest event read: follow the job's events after it for what comes next

    @property
    def downsampled(self) -> bool:
        return len(self.timestep) < self.points


def read_series(db: Database, job_id: str, kind: str, metric: str, max_points: int) -> Series:
    """``metric`` of the job's ``kind`` metrics (superseded ones left out), at most ``max_points`` long:
    its points from ``metric_chunks`` (packed arrays, a few rows for thousands of points), bucketed by
    ``downsample``; ``last_seq`` is the job's newest event in the same read."""
    with db.read() as session:
        last_seq = session.scalar(select(func.max(EVENTS.c.seq)).where(EVENTS.c.job_id == job_id)) or 0
        timesteps, values = metric_chunks.read(session, job_id, kind, metric)
    return downsample(timesteps, values, max_points, last_seq)


def downsample(timesteps: np.ndarray, values: np.ndarray, max_points: int, last_seq: int = 0) -> Series:
    """At most ``max_points`` points: all of them when they fit, else ``max_points`` buckets of
    consecutive points, each at its last timestep with its mean, min and max. As SQL's ``NTILE``: with
    n points, every bucket holds n // max_points of them and the first n % max_points one more."""
    n = len(values)
    if n <= max_points:
        listed = values.tolist()
        return Series(timesteps.tolist(), listed, listed, listed, n, last_seq)
    size, extra = divmod(n, max_points)
    sizes = np.full(max_points, size, dtype=np.int64)
    sizes[:extra] += 1
    ends = np.cumsum(sizes)
    starts = ends - sizes
    sums = np.add.reduceat(values, starts)
    return Series(timesteps[ends - 1].tolist(), (sums / sizes).tolist(),
                  np.minimum.reduceat(values, starts).tolist(), np.maximum.reduceat(values, starts).tolist(),
                  n, last_seq)
