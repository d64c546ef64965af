"""One metric of one job as a series for a chart, downsampled to a bounded number of points that keep
each bucket's min and max (as W&B's charts do), so the page of a million-step job loads as fast as a
short one's. ``read_series`` buckets in the database; ``downsample`` is the plain reference of the same
buckets (``tests/test_series.py`` holds them equal, and ``downsample`` to a plain loop).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy import func, select

from rltrain_service.db.engine import Database
from rltrain_service.db.models import EVENTS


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
    """``metric`` of the job's ``kind`` metrics (superseded ones left out), at most ``max_points`` long.

    The buckets are made by the database (``NTILE`` over the points in order, then one row per bucket), so
    only the buckets travel: a 200k-point series costs one pass in C, not 200k Python rows. ``downsample``
    is the same computation written plainly; ``tests/test_series.py`` holds the two equal."""
    events = EVENTS.c
    # One JSON path (a path of two steps makes SQLite re-serialise each row's values object).
    value = events.data[("values", metric)].as_float().label("value")
    points = (select(events.seq, events.timestep, value)
              .where(events.job_id == job_id, events.type == "metric", events.kind == kind,
                     events.superseded.is_(False))
              .subquery())
    numbered = (select(points.c.timestep, points.c.value,
                       func.ntile(max_points).over(order_by=points.c.seq).label("bucket"))
                .where(points.c.value.is_not(None))
                .subquery())
    query = (select(func.max(numbered.c.timestep), func.avg(numbered.c.value), func.min(numbered.c.value),
                    func.max(numbered.c.value), func.count())
             .group_by(numbered.c.bucket)
             .order_by(numbered.c.bucket))
    with db.read() as session:
        rows = session.connection().execute(query).fetchall()
        last_seq = session.scalar(select(func.max(events.seq)).where(events.job_id == job_id)) or 0
    return Series([int(r[0]) for r in rows], [float(r[1]) for r in rows], [float(r[2]) for r in rows],
                  [float(r[3]) for r in rows], sum(int(r[4]) for r in rows), last_seq)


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
